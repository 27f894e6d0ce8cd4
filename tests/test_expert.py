"""The mink expert: its MuJoCo twin agrees with the simulator, and it servoes to < 1 px."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

import tasks
from pipeline.expert import MinkExpert, inject_noise, load_twin, urdf_velocity_limits
from tasks.ur5e import CAMERA_OPTICAL_LINK, HOME_QPOS, JOINT_NAMES


@pytest.fixture(scope="module")
def env():
    env = gym.make(tasks.ENV_ID)
    yield env
    env.close()


def rotation_matrix(quaternion_wxyz: np.ndarray) -> np.ndarray:
    matrix = np.zeros(9)
    mujoco.mju_quat2Mat(matrix, quaternion_wxyz / np.linalg.norm(quaternion_wxyz))
    return matrix.reshape(3, 3)


def test_twin_joints_match_the_simulator(env):
    model = load_twin()
    assert [model.joint(i).name for i in range(model.njnt)] == JOINT_NAMES
    assert [j.name for j in env.unwrapped.agent.robot.get_active_joints()] == JOINT_NAMES
    assert set(urdf_velocity_limits()) == set(JOINT_NAMES)


def test_twin_camera_pose_matches_the_simulator(env):
    robot = env.unwrapped.agent.robot
    expert = MinkExpert()
    rng = np.random.default_rng(0)
    for qpos in [HOME_QPOS, *rng.uniform(-np.pi, np.pi, size=(10, 6))]:
        robot.set_qpos(torch.tensor(qpos[None], dtype=torch.float32))
        sim = robot.links_map[CAMERA_OPTICAL_LINK].pose.raw_pose[0].numpy().astype(np.float64)
        expert.sync(robot.get_qpos()[0].numpy())
        twin = expert.camera_pose()
        np.testing.assert_allclose(twin[:3], sim[:3], atol=1e-5)
        np.testing.assert_allclose(rotation_matrix(twin[3:]), rotation_matrix(sim[3:]), atol=1e-5)


def test_camera_velocity_is_expressed_in_the_camera_frame():
    """J_body[:3] @ qdot equals the finite-difference camera displacement rotated into the camera frame."""
    expert = MinkExpert()
    qdot = np.array([0.02, -0.03, 0.01, 0.04, -0.02, 0.03])
    dt = 1e-4
    expert.sync(HOME_QPOS)
    before = expert.camera_pose()
    velocity = expert.camera_velocity(qdot)
    expert.sync(HOME_QPOS + qdot * dt)
    after = expert.camera_pose()
    expected = rotation_matrix(before[3:]).T @ (after[:3] - before[:3]) / dt
    np.testing.assert_allclose(velocity, expected, atol=1e-5)


def test_expert_servoes_to_sub_pixel_error(env):
    expert = MinkExpert.from_env(env)
    for seed in (1, 2, 3):
        obs, _ = env.reset(seed=seed)
        for _ in range(env.unwrapped.HORIZON):
            action = expert(obs)
            assert action.shape == (1, 2) and np.all(np.abs(action) <= 1)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated[0] or truncated[0]:
                break
        assert bool(info["success"][0]), f"seed {seed}: no success"
        assert float(info["px_error"][0]) < 1.0, f"seed {seed}: final error {float(info['px_error'][0]):.2f} px"


def test_expert_saturates_far_from_the_goal_and_keeps_direction():
    expert = MinkExpert(num_axes=3)
    expert.sync(HOME_QPOS)
    goal = expert.camera_pose()
    goal[0] += 0.10  # 10 cm along world x
    action = expert.act(HOME_QPOS[None], goal[None])[0]
    assert action.shape == (3,) and np.isclose(np.abs(action).max(), 1.0)
    # Home camera: image y = base -x, so the camera must move along its -y axis.
    assert action[1] == pytest.approx(-1.0) and abs(action[0]) < 0.02 and abs(action[2]) < 0.02


def test_inject_noise_clips_and_leaves_clean_action_alone():
    rng = np.random.default_rng(0)
    clean = np.array([[0.9, -0.2]], dtype=np.float32)
    np.testing.assert_array_equal(inject_noise(clean, 0.0, rng), clean)
    noisy = np.stack([inject_noise(clean, 0.3, rng) for _ in range(2000)])
    assert noisy.dtype == np.float32 and np.all(np.abs(noisy) <= 1.0)
    assert np.std(noisy[..., 1]) == pytest.approx(0.3, rel=0.1)
    np.testing.assert_array_equal(clean, np.array([[0.9, -0.2]], dtype=np.float32))


def test_expert_reaches_the_goal_pose_on_realistic_scenes():
    """Three axes: the expert also servoes the drawn start height back to the goal height."""
    env = gym.make(tasks.ENV_ID, variant="realistic")
    try:
        expert = MinkExpert.from_env(env)
        assert expert.num_axes == 3
        for seed in (1, 2):
            obs, _ = env.reset(seed=seed)
            start = abs(float(obs["extra"]["height_error"][0]))
            for _ in range(env.unwrapped.HORIZON):
                obs, _, terminated, truncated, info = env.step(expert(obs))
                if terminated[0] or truncated[0]:
                    break
            assert bool(info["success"][0]), f"seed {seed}: no success"
            assert float(info["px_error"][0]) < 1.0
            assert abs(float(info["height_error"][0])) < min(0.002, start)
    finally:
        env.close()
