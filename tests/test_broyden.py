"""The Broyden image-Jacobian estimator and the uncalibrated IBVS policy, on known linear maps."""

import numpy as np
import pytest
import torch

from pipeline.broyden import BroydenConfig, BroydenIBVS, BroydenJacobian
from pipeline.rollout import proportional_policy


def rotation(deg: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    return np.array([[c, -s], [s, c]])


def test_broyden_updates_recover_a_known_linear_map():
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(3, 4, 2))  # three envs, 4 outputs, 2 inputs
    estimator = BroydenJacobian(num_envs=3, n_out=4, n_in=2)
    rows = np.arange(3)
    for _ in range(60):
        da = rng.normal(size=(3, 2))
        estimator.update(rows, np.einsum("noi,ni->no", truth, da), da)
    np.testing.assert_allclose(estimator.jacobian, truth, atol=1e-8)
    before = estimator.jacobian.copy()
    estimator.update(rows, rng.normal(size=(3, 4)), np.zeros((3, 2)))  # no action: nothing to learn
    np.testing.assert_array_equal(estimator.jacobian, before)
    x = estimator.solve(rows, np.einsum("noi,ni->no", truth, np.ones((3, 2))))
    np.testing.assert_allclose(x, np.ones((3, 2)), atol=1e-5)
    with pytest.raises(ValueError, match="alpha"):
        BroydenJacobian(1, 2, 2, alpha=0.0)


def servo_linear_plant(policy, jacobian: np.ndarray, e0: np.ndarray, steps: int = 60) -> np.ndarray:
    """Run ``policy`` on e(t+1) = e(t) + J a(t) with the servo state's layout (e_x, e_y, gamma, a(t-1));
    returns the errors (steps + 1, num_envs, 2)."""
    e, a = e0.copy(), np.zeros_like(e0)
    errors = [e.copy()]
    for _ in range(steps):
        state = np.concatenate([e, np.ones((len(e), 1)), a], -1)
        a = np.clip(policy({"state": torch.as_tensor(state, dtype=torch.float32)}).numpy(), -1, 1)
        e = e + np.einsum("nij,nj->ni", jacobian, a)
        errors.append(e.copy())
    return np.array(errors)


def test_broyden_ibvs_probes_then_servoes_where_nominal_ibvs_diverges():
    """A camera rotated by psi about its axis with a longer focal length: the nominal law a = k e
    makes the loop a rotation by psi, so it diverges for |psi| > 90 deg; Broyden IBVS converges."""
    psis = [0.0, 60.0, 120.0, 170.0, -150.0]
    scale = 0.027 * np.array([1.0, 1.25, 0.8, 1.1, 0.9])  # normalised error per unit action per step
    jacobian = np.stack([-k * rotation(-psi) for psi, k in zip(psis, scale)])
    e0 = np.tile([[0.3, -0.2]], (len(psis), 1))
    policy = BroydenIBVS(num_envs=len(psis), action_dim=2)
    policy.reset(range(len(psis)))
    errors = servo_linear_plant(policy, jacobian, e0)
    assert policy.probe_length == 4
    np.testing.assert_allclose(policy.estimator.jacobian, jacobian, atol=1e-6)  # exact after probing a linear map
    assert np.all(np.linalg.norm(errors[-1], axis=-1) < 1e-3)
    nominal = servo_linear_plant(proportional_policy(10.0, "matcher"), jacobian, e0)
    final = np.linalg.norm(nominal[-1], axis=-1)
    assert np.all(final[:2] < 1e-3) and np.all(final[2:] > 0.3)  # |psi| > 90: the nominal law runs away


def test_reset_restarts_the_probing_of_those_envs_only():
    policy = BroydenIBVS(num_envs=2, action_dim=2, config=BroydenConfig(probe=0.4, probe_steps=1))
    state = torch.zeros(2, 5)
    np.testing.assert_allclose(policy({"state": state}).numpy(), [[0.4, 0.0], [0.4, 0.0]])
    np.testing.assert_allclose(policy({"state": state}).numpy(), [[0.0, 0.4], [0.0, 0.4]])
    policy.reset([1])
    third = policy({"state": state}).numpy()
    np.testing.assert_allclose(third[1], [0.4, 0.0])
    assert policy.steps.tolist() == [3, 1]
