"""pipeline.servo_env and pipeline.rollout: parallel CPU envs in worker processes give the same
episodes as one env, and the one episode loop keeps its bookkeeping right."""

import numpy as np
import pytest
import torch

from pictures import is_figure, read_png

from pipeline.rollout import proportional_policy, run_episode, run_episodes, summarize
from pipeline.servo_env import CPUProcessVectorEnv, make_servo_env

SEEDS = [21, 22, 23]


@pytest.fixture(scope="module")
def single():
    env = make_servo_env()
    yield env
    env.close()


def test_two_workers_reproduce_one_env_episode_for_episode(single):
    policy = proportional_policy(10.0, error_key="matcher")
    reference = [run_episode(single, policy, seed, keep_final_obs=True) for seed in SEEDS]
    env = make_servo_env(num_envs=2)
    try:
        assert isinstance(env, CPUProcessVectorEnv) and env.control_freq == single.unwrapped.control_freq
        parallel = list(run_episodes(env, policy, SEEDS, keep_final_obs=True))
    finally:
        env.close()
    assert [e.seed for e in parallel] == SEEDS  # seed order, although the envs finish in any order
    for ref, par in zip(reference, parallel):
        assert ref.metrics() == par.metrics()
        np.testing.assert_array_equal(ref.final_obs["state"].numpy(), par.final_obs["state"].numpy())
        np.testing.assert_array_equal(ref.final_obs["sensor_data"]["wrist"]["rgb"].numpy(),
                                      par.final_obs["sensor_data"]["wrist"]["rgb"].numpy())


def test_episode_bookkeeping_and_hooks(single):
    calls = []

    class Recorder:
        def reset(self, env_indices, seeds):
            calls.append(("reset", list(env_indices), list(seeds)))

        def __call__(self, obs):
            return torch.zeros(1, 2)  # stand still: never reaches the threshold

    steps = []
    episode = run_episode(single, Recorder(), 5, max_steps=4, record=True, on_step=steps.append)
    assert calls == [("reset", [0], [5])]
    assert episode.length == len(steps) == 4 and episode.steps_to_threshold is None
    assert [s.episode for s in steps] == [episode] * 4 and not any(s.done for s in steps)
    assert episode.episode_return == sum(s.reward for s in steps) == -4.0
    assert len(episode.images) == len(episode.true_px) == len(episode.matched_px) == 5  # reset + 4 steps
    assert episode.template.shape == (32, 32, 3)
    ibvs = run_episode(single, proportional_policy(10.0, error_key="true"), 5)
    assert ibvs.success and ibvs.steps_to_threshold is not None and ibvs.final_px_error < 12.8
    summary = summarize([episode, ibvs])
    assert summary["success_rate"] == 0.5 and summary["median_steps_to_threshold"] == ibvs.steps_to_threshold


def test_factory_rejects_bad_arguments():
    with pytest.raises(ValueError, match="num_envs"):
        make_servo_env(num_envs=0)
    with pytest.raises(ValueError, match="sim_backend"):
        make_servo_env(sim_backend="mujoco")
    with pytest.raises(ValueError, match="variant"):
        make_servo_env(variant="photoreal")


def test_episode_trace_aligns_each_state_with_the_action_taken_on_it(single, tmp_path):
    from pipeline.evaluation import ibvs_actions, save_action_picture

    ibvs = run_episode(single, proportional_policy(7.0, error_key="matcher"), 6)
    assert len(ibvs.states) == len(ibvs.actions) == len(ibvs.px_errors) == ibvs.length
    np.testing.assert_allclose(ibvs_actions(ibvs, 7.0), np.stack(ibvs.actions), atol=1e-6)  # its own law
    assert ibvs.px_errors[-1] == pytest.approx(ibvs.final_px_error)
    torch.manual_seed(0)
    wandering = run_episode(single, lambda obs: torch.rand(1, 2) * 2 - 1, 6, max_steps=8)
    assert np.abs(ibvs_actions(wandering, 7.0) - np.stack(wandering.actions)).max() > 0.1
    picture = read_png(save_action_picture(tmp_path / "actions.png", "random", [wandering, ibvs], 7.0))
    assert is_figure(picture, 7, 1.7 * 3 + 0.6) and picture.std() > 10  # v_x, v_y and the pixel error
