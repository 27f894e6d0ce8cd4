"""The UR5e model, the tool-velocity controller and the UR5eVisualServo-v1 task on the CPU sim."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

from tasks import ENV_ID
from tasks.ur5e import CAMERA_OPTICAL_LINK, HOME_QPOS, UR5eWristCam
from tasks.visual_servo import (CONTROL_MODES, REALISTIC_SCENE_VARIANTS, TEMPLATE_SIZE, UNCALIBRATED_VARIANTS,
                                VARIANTS, UR5eVisualServoEnv, variant_action_dim)

DH_D = [0.1625, 0, 0, 0.1333, 0.0997, 0.0996]
DH_A = [0, -0.425, -0.3922, 0, 0, 0]
DH_ALPHA = [math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0]


def dh_flange_pose(q) -> np.ndarray:
    """4x4 base->flange transform from the published UR5e standard DH parameters."""
    T = np.eye(4)
    for theta, d, a, alpha in zip(q, DH_D, DH_A, DH_ALPHA):
        ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]])
    return T


def quat_to_matrix(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@pytest.fixture(scope="module")
def env():
    e = gym.make(ENV_ID, obs_mode="rgb+segmentation")
    yield e
    e.close()


def wrist(obs, key="rgb"):
    return obs["sensor_data"]["wrist"][key][0].numpy()


def servo_with_true_error(env, obs, steps, gain=10.0):
    """Proportional control on the simulator's true error; returns the last step's outputs."""
    out = None
    for _ in range(steps):
        out = env.step(torch.clamp(gain * obs["extra"]["true_error"], -1, 1))
        obs = out[0]
        if out[2].any() or out[3].any():
            break
    return out


def test_the_variant_table_gives_the_names_derived_from_it():
    assert VARIANTS == ("default", "realistic", "uncalibrated", "hard")
    assert CONTROL_MODES == {"default": "pd_tool_vel", "realistic": "pd_tool_vel_z", "uncalibrated": "pd_tool_vel",
                             "hard": "pd_tool_vel_z"}
    assert [variant_action_dim(v) for v in VARIANTS] == [2, 3, 2, 3]
    assert variant_action_dim("default", "pd_tool_vel_z") == 3
    assert REALISTIC_SCENE_VARIANTS == ("realistic", "hard") and UNCALIBRATED_VARIANTS == ("uncalibrated", "hard")
    task = UR5eVisualServoEnv
    assert (task.SPAWN_HALF_RANGE, task.REALISTIC_SPAWN_HALF_RANGE, task.UNCALIBRATED_TARGET_HALF_RANGE,
            task.HARD_TARGET_HALF_RANGE) == (0.11, 0.10, 0.075, 0.05)
    assert (task.START_HEIGHT_RANGE, task.HEIGHT_TOL, task.NUM_CLUTTER) == ((0.22, 0.42), 0.01, 3)
    assert (task.MOUNT_PSI_RANGE, task.MOUNT_TILT_MAX, task.FOCAL_FACTOR_RANGE) == ((-180.0, 180.0), 3.0, (0.8, 1.25))


def test_flange_forward_kinematics_matches_dh(env):
    robot = env.unwrapped.agent.robot
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = rng.uniform(-math.pi, math.pi, 6)
        robot.set_qpos(torch.tensor(q[None], dtype=torch.float32))
        pose = robot.links_map["flange"].pose
        expected = dh_flange_pose(q)
        np.testing.assert_allclose(pose.p[0].numpy(), expected[:3, 3], atol=1e-6)
        np.testing.assert_allclose(quat_to_matrix(pose.q[0].numpy().astype(np.float64)), expected[:3, :3], atol=1e-5)


def test_shapes_and_dtypes(env):
    obs, _ = env.reset(seed=0)
    assert wrist(obs).shape == (256, 256, 3) and wrist(obs).dtype == np.uint8
    assert obs["extra"]["template"].shape == (1, TEMPLATE_SIZE, TEMPLATE_SIZE, 3)
    assert obs["extra"]["template"].dtype == torch.uint8
    assert obs["extra"]["goal_image"].shape == (1, 256, 256, 3)
    assert obs["extra"]["true_error"].shape == (1, 2) and obs["extra"]["true_error"].dtype == torch.float32
    assert obs["extra"]["camera_pose"].shape == (1, 7)
    assert env.action_space.shape == (2,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    intrinsic = obs["sensor_param"]["wrist"]["intrinsic_cv"][0].numpy()
    np.testing.assert_allclose(intrinsic, env.unwrapped.intrinsics.numpy(), rtol=1e-4)
    assert env.unwrapped.num_distractors >= 3
    assert obs["extra"]["object_kinds"].shape == (1, 1 + env.unwrapped.num_distractors)


def test_scenes_use_every_primitive_kind_and_vary_lighting(env):
    kinds, lights = set(), []
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        kinds |= set(obs["extra"]["object_kinds"][0].tolist())
        lights.append(obs["extra"]["light_params"][0].numpy())
    assert kinds == {0, 1, 2, 3}
    assert np.ptp(np.stack(lights), axis=0).min() > 0.05


def test_same_seed_same_scene_different_seed_different_scene(env):
    a, _ = env.reset(seed=11)
    a_img, a_tpl = wrist(a).copy(), a["extra"]["template"].clone()
    env.step(np.array([1.0, 0.0]))
    b, _ = env.reset(seed=11)
    assert np.array_equal(a_img, wrist(b))
    assert torch.equal(a_tpl, b["extra"]["template"])
    c, _ = env.reset(seed=12)
    assert not np.array_equal(a_img, wrist(c))


def test_projection_matches_segmentation(env):
    obs, _ = env.reset(seed=3)
    mask = wrist(obs, "segmentation")[..., 0] == int(obs["extra"]["target_seg_id"][0])
    ys, xs = np.nonzero(mask)
    assert len(xs) > 50
    centroid = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
    np.testing.assert_allclose(obs["extra"]["target_pixel"][0].numpy(), centroid, atol=2.0)


def test_template_is_cut_around_the_target(env):
    """At the goal pose the target's mask is centred where the template is cut (the image centre)."""
    obs, _ = env.reset(seed=5)
    obs, *_ = servo_with_true_error(env, obs, 80)
    px_error = obs["extra"]["true_error"][0].numpy() * 128
    assert np.linalg.norm(px_error) < 3.0
    mask = wrist(obs, "segmentation")[..., 0] == int(obs["extra"]["target_seg_id"][0])
    ys, xs = np.nonzero(mask)
    np.testing.assert_allclose([xs.mean() + 0.5, ys.mean() + 0.5], 128 + px_error, atol=1.5)
    lo, hi = 128 - TEMPLATE_SIZE // 2, 128 + TEMPLATE_SIZE // 2
    assert mask[lo:hi, lo:hi].sum() >= 0.97 * mask.sum(), "the target must lie inside the template window"
    camera = obs["extra"]["camera_pose"][0].numpy()
    goal = obs["extra"]["goal_camera_pose"][0].numpy()
    np.testing.assert_allclose(camera[:3], goal[:3], atol=5e-3)


def test_proportional_control_succeeds(env):
    obs, _ = env.reset(seed=1)
    obs, reward, terminated, truncated, info = servo_with_true_error(env, obs, 100)
    assert bool(info["success"]) and bool(terminated) and float(reward) == 0.0
    assert float(info["px_error"]) < 1.0


def test_target_out_of_view_terminates_with_return_minus_200(env):
    obs, _ = env.reset(seed=2)
    away = -torch.sign(obs["extra"]["true_error"])  # move the camera away from the target
    total, info = 0.0, None
    for step in range(150):
        obs, reward, terminated, truncated, info = env.step(away)
        total += float(reward)
        if terminated:
            break
    assert bool(terminated) and bool(info["fail"]) and bool(info["target_out_of_view"])
    assert not bool(info["success"])
    assert total == pytest.approx(-200.0)


def test_leaving_the_workspace_terminates():
    env = gym.make(ENV_ID, control_mode="pd_tool_vel_z")
    try:
        obs, _ = env.reset(seed=4)
        assert env.action_space.shape == (3,)
        total = 0.0
        off_centre = torch.tensor([[0.3, 0.0]])  # keep the target in view but outside the success threshold
        for _ in range(100):  # ... while descending along the optical axis
            xy = torch.clamp(10 * (obs["extra"]["true_error"] - off_centre), -1, 1)
            action = torch.cat([xy, torch.ones(1, 1)], -1)
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            if terminated:
                break
        assert bool(info["outside_workspace"]) and not bool(info["target_out_of_view"])
        assert total == pytest.approx(-200.0)
        assert float(obs["extra"]["camera_pose"][0, 2]) < UR5eVisualServoEnv.WORKSPACE_LOW[2]
    finally:
        env.close()


def test_velocity_command_moves_the_camera_along_its_own_axes(env):
    env.reset(seed=0)
    link = env.unwrapped.agent.robot.links_map[CAMERA_OPTICAL_LINK]
    for _ in range(3):  # past the PD drives' start-up lag, the camera moves at the commanded speed
        env.step(np.array([1.0, 0.0]))
    before = link.pose.p[0].numpy().copy()
    rotation = quat_to_matrix(link.pose.q[0].numpy().astype(np.float64))
    for _ in range(5):
        env.step(np.array([1.0, 0.0]))
    moved_in_camera = rotation.T @ (link.pose.p[0].numpy() - before)
    expected = 5 * UR5eWristCam.MAX_SPEED / env.unwrapped.control_freq
    assert moved_in_camera[0] == pytest.approx(expected, rel=0.05)
    assert abs(moved_in_camera[1]) < 0.1 * expected and abs(moved_in_camera[2]) < 0.1 * expected


def test_out_of_range_actions_are_clipped_consistently(env):
    env.reset(seed=8)
    for _ in range(3):
        big, *_ = env.step(np.array([7.0, -3.0]))
    env.reset(seed=8)
    for _ in range(3):
        unit, *_ = env.step(np.array([1.0, -1.0]))
    assert torch.equal(big["extra"]["camera_pose"], unit["extra"]["camera_pose"])


@pytest.mark.parametrize("bad, message", [
    (np.array([np.nan, 0.0]), "NaN"),
    (np.array([0.0, np.inf]), "NaN or inf"),
    (np.zeros(3), "shape"),
    (np.zeros((1, 1)), "shape"),
])
def test_bad_actions_raise_clear_errors(env, bad, message):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(bad)


def test_home_configuration_looks_straight_down(env):
    env.reset(seed=0)
    robot = env.unwrapped.agent.robot
    np.testing.assert_allclose(robot.get_qpos()[0].numpy(), HOME_QPOS, atol=1e-5)
    rotation = quat_to_matrix(robot.links_map[CAMERA_OPTICAL_LINK].pose.q[0].numpy().astype(np.float64))
    np.testing.assert_allclose(rotation[:, 2], [0, 0, -1], atol=1e-4)


def test_gymnasium_env_checker_passes():
    from gymnasium.utils.env_checker import check_env
    single = CPUGymWrapper(gym.make(ENV_ID))
    try:
        # skip_close_check: it re-creates the env from its spec, which ManiSkill's TimeLimitWrapper does not support
        check_env(single, skip_render_check=True, skip_close_check=True)
    finally:
        single.close()
