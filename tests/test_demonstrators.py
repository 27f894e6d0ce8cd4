"""The demonstrators without privileges (pipeline.demonstrators): the operator model's delay, smoothing
and seeded jitter, and a recorded IBVS demonstration whose actions are the IBVS law on its own states."""

import numpy as np
import pytest
import torch

from pipeline.data.collect import CollectConfig, demonstration_episodes
from pipeline.demonstrators import IBVS_GAIN, Operator, OperatorModel


def matcher_state(error_x: float, error_y: float, rows: int = 1) -> dict:
    """A 2-axis servo state s = (e_x, e_y, gamma, a_prev_x, a_prev_y) with the given matcher error."""
    return {"state": torch.tensor([[error_x, error_y, 0.9, 0.0, 0.0]] * rows)}


def test_the_operator_reacts_after_its_delay_and_closes_the_gap_by_its_smoothing():
    model = OperatorModel(gain=5.0, lag_steps=2, smoothing=0.5, jitter=0.0)
    operator = Operator(model, num_envs=1, action_dim=2)
    operator.reset([0], [0])
    outputs = [operator(matcher_state(0.1, -0.05))[0] for _ in range(6)]
    np.testing.assert_array_equal(outputs[0], [0.0, 0.0])  # nothing seen yet: the delay
    np.testing.assert_array_equal(outputs[1], [0.0, 0.0])
    command = np.array([0.5, -0.25])  # gain * e
    for k, output in enumerate(outputs[2:], start=1):  # u(t) = u(t-1) + 0.5 (command - u(t-1))
        np.testing.assert_allclose(output, (1 - 0.5 ** k) * command, rtol=1e-6)


def test_the_operator_saturates_and_its_jitter_depends_only_on_the_episode_seed():
    model = OperatorModel(jitter=0.05, lag_steps=0, smoothing=1.0)
    two = Operator(model, num_envs=2, action_dim=2)
    two.reset([0, 1], [7, 8])
    first = np.stack([two(matcher_state(1.0, 0.01, rows=2)) for _ in range(5)])
    assert np.all(first <= 1.0) and first[:, :, 0].mean() > 0.95  # the law saturates at 1, jitter stays within it
    assert 0.01 < np.std(first[:, :, 1]) < 0.1 and abs(first[:, :, 1].mean() - 0.05) < 0.05  # 5 * 0.01 + jitter
    alone = Operator(model, num_envs=1, action_dim=2)
    alone.reset([0], [8])
    again = np.stack([alone(matcher_state(1.0, 0.01)) for _ in range(5)])
    np.testing.assert_array_equal(again[:, 0], first[:, 1])  # seed 8's jitter, whatever env ran it


@pytest.mark.parametrize("bad", [dict(gain=0.0), dict(lag_steps=-1), dict(smoothing=0.0), dict(jitter=-0.1)])
def test_an_impossible_operator_is_refused(bad):
    with pytest.raises(ValueError, match="operator model needs"):
        OperatorModel(**bad)


def test_an_ibvs_demonstration_records_the_ibvs_law_on_the_states_it_saw():
    config = CollectConfig(demonstrator="ibvs", noise=0.0)
    episode = next(demonstration_episodes([3], config))
    states = np.stack([frame["state"] for frame in episode.frames])
    actions = np.stack([frame["action"] for frame in episode.frames])
    np.testing.assert_allclose(actions, np.clip(IBVS_GAIN * states[:, :2], -1, 1), atol=1e-6)
    assert episode.success and episode.frames[-1]["success"]
    assert config.data_settings()["demonstrator"] == "ibvs" and "operator" not in config.data_settings()
    assert CollectConfig(demonstrator="operator").data_settings()["operator"]["lag_steps"] == 2
