"""The realistic scene variant of UR5eVisualServo-v1: textures, clutter, start height, 3-axis
action and the height-aware success rule."""

import cv2
import gymnasium as gym
import numpy as np
import pytest
import torch

from pipeline.rollout import proportional_policy
from tasks import ENV_ID
from tasks.textures import PHOTO_SOURCES, load_photo, procedural_image, texture_bank
from tasks.ur5e import CAMERA_OPTICAL_LINK, HOME_CAMERA_HEIGHT, HOME_QPOS, camera_height_qpos
from tasks.visual_servo import TEMPLATE_SIZE, UR5eVisualServoEnv


@pytest.fixture(scope="module")
def env():
    e = gym.make(ENV_ID, variant="realistic", obs_mode="rgb+segmentation")
    yield e
    e.close()


def target_mask(obs) -> np.ndarray:
    seg = obs["sensor_data"]["wrist"]["segmentation"][0, ..., 0].numpy()
    return seg == int(obs["extra"]["target_seg_id"][0])


@pytest.mark.parametrize("kwargs, message", [
    (dict(variant="photoreal"), "unknown variant"),
    (dict(variant="realistic", control_mode="pd_tool_vel"), "pd_tool_vel_z"),
    (dict(num_clutter=2), "num_clutter"),
])
def test_bad_variant_arguments_raise_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        gym.make(ENV_ID, **kwargs)


def test_photographs_load_offline_and_the_bank_has_every_family():
    for name in PHOTO_SOURCES:
        photo = load_photo(name)
        assert photo.ndim == 3 and photo.shape[2] == 3 and photo.dtype == np.uint8 and photo.std() > 10
    bank = texture_bank()
    assert set(bank.object_families) == {f"photo:{n}" for n in PHOTO_SOURCES} | {"noise", "stripes", "checkers"}
    assert all(im.shape == (128, 128, 3) and im.std() > 5 for im in bank.object_images)
    assert all(im.shape == (512, 512, 3) and im.std() > 5 for im in bank.table_images)
    a, b = (procedural_image("checkers", np.random.RandomState(s), 64) for s in (0, 1))
    assert not np.array_equal(a, b)
    with pytest.raises(ValueError, match="unknown procedural"):
        procedural_image("plaid", np.random.RandomState(0), 64)


def test_camera_height_qpos_moves_the_camera_straight_up_and_down(env):
    robot = env.unwrapped.agent.robot
    np.testing.assert_allclose(camera_height_qpos(HOME_CAMERA_HEIGHT), HOME_QPOS, atol=1e-12)
    robot.set_qpos(torch.tensor(HOME_QPOS[None], dtype=torch.float32))
    home = robot.links_map[CAMERA_OPTICAL_LINK].pose.raw_pose[0].numpy().copy()
    for height in UR5eVisualServoEnv.START_HEIGHT_RANGE:
        robot.set_qpos(torch.tensor(camera_height_qpos(height)[None], dtype=torch.float32))
        pose = robot.links_map[CAMERA_OPTICAL_LINK].pose.raw_pose[0].numpy()
        np.testing.assert_allclose(pose[:3], [*home[:2], height], atol=1e-5)
        np.testing.assert_allclose(np.abs(pose[3:]), np.abs(home[3:]), atol=1e-5)


def test_episode_layout_height_and_observations(env):
    heights = []
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        extra = obs["extra"]
        assert env.action_space.shape == (3,)
        assert extra["template"].shape == (1, TEMPLATE_SIZE, TEMPLATE_SIZE, 3)
        h = float(extra["start_height"][0])
        low, high = UR5eVisualServoEnv.START_HEIGHT_RANGE
        assert low <= h <= high
        assert float(extra["camera_pose"][0, 2]) == pytest.approx(h, abs=1e-4)
        assert float(extra["goal_camera_pose"][0, 2]) == pytest.approx(HOME_CAMERA_HEIGHT, abs=1e-4)
        assert float(extra["height_error"][0]) == pytest.approx(h - HOME_CAMERA_HEIGHT, abs=1e-4)
        assert target_mask(obs).sum() > 30, "the target starts in view"
        heights.append(h)
    assert np.ptp(heights) > 0.03


def test_same_seed_same_scene_different_seed_different_scene(env):
    a, _ = env.reset(seed=21)
    a_img = a["sensor_data"]["wrist"]["rgb"][0].clone()
    env.step(np.array([1.0, 0.0, 0.5]))
    b, _ = env.reset(seed=21)
    assert torch.equal(a_img, b["sensor_data"]["wrist"]["rgb"][0])
    assert torch.equal(a["extra"]["template"], b["extra"]["template"])
    c, _ = env.reset(seed=22)
    assert not torch.equal(a_img, c["sensor_data"]["wrist"]["rgb"][0])


def test_table_and_objects_are_textured(env):
    """The table shows texture (not a flat colour) and the target's pixels are not one flat colour."""
    obs, _ = env.reset(seed=3)
    rgb = obs["sensor_data"]["wrist"]["rgb"][0].numpy().astype(np.float64)
    seg = obs["sensor_data"]["wrist"]["segmentation"][0, ..., 0].numpy()
    table = seg == int(env.unwrapped.table.per_scene_id[0])
    assert table.mean() > 0.5
    gray = rgb.mean(-1)
    local = np.abs(np.diff(gray, axis=1))[table[:, 1:] & table[:, :-1]]
    assert local.mean() > 3.0, "neighbouring table pixels should differ (texture)"
    goal = obs["extra"]["goal_image"][0].numpy().astype(np.float64)
    centre = goal[118:138, 118:138].reshape(-1, 3)
    assert centre.std(0).max() > 5.0


def test_clutter_appears_after_the_template_and_can_occlude_the_target(env):
    for seed in range(30):
        obs, _ = env.reset(seed=seed)
        if float(obs["extra"]["occluder_cover"][0]) > 0.25:
            break
    else:
        pytest.fail("no occluded target in 30 seeds")
    visible = target_mask(obs).sum()
    task = env.unwrapped
    task._hide_clutter(torch.arange(1))
    unoccluded = target_mask(task.get_obs()).sum()
    assert 0.2 * unoccluded < visible < 0.95 * unoccluded


def test_success_needs_the_goal_height(env):
    """Centring the target at the wrong height never succeeds; servoing the height as well does."""
    obs, _ = env.reset(seed=0)
    assert abs(float(obs["extra"]["height_error"][0])) > 0.03, "pick a seed that starts off the goal height"
    for _ in range(40):
        xy = torch.clamp(10 * obs["extra"]["true_error"], -1, 1)
        obs, reward, terminated, truncated, info = env.step(torch.cat([xy, torch.zeros(1, 1)], -1))
    assert float(info["px_error"][0]) < 5 and not bool(info["within_threshold"][0]) and not bool(info["success"][0])
    assert float(reward[0]) == -1.0
    ibvs = proportional_policy(10.0, error_key="true", action_dim=3)  # camera z points down: too high -> v_z > 0
    for _ in range(100):
        obs, reward, terminated, truncated, info = env.step(ibvs(obs))
        if bool(terminated[0]):
            break
    assert bool(info["success"][0]) and abs(float(info["height_error"][0])) < UR5eVisualServoEnv.HEIGHT_TOL


def test_episodes_report_the_final_height_error(env):
    from pipeline.rollout import run_episode
    still = run_episode(env, lambda obs: torch.zeros(1, 3), 0, max_steps=3)
    obs, _ = env.reset(seed=0)
    assert still.final_height_error_cm == pytest.approx(100 * float(obs["extra"]["height_error"][0]), abs=0.05)
    servoed = run_episode(env, proportional_policy(10.0, error_key="true", action_dim=3), 0)
    assert servoed.success and abs(servoed.final_height_error_cm) < 100 * UR5eVisualServoEnv.HEIGHT_TOL
    assert servoed.metrics()["final_height_error_cm"] == servoed.final_height_error_cm


def test_realistic_without_clutter_or_distractors():
    env = gym.make(ENV_ID, variant="realistic", num_clutter=0, num_distractors=0)
    try:
        obs, _ = env.reset(seed=4)
        assert obs["extra"]["object_kinds"].shape == (1, 1) and float(obs["extra"]["occluder_cover"][0]) == 0.0
        obs, *_ = env.step(np.zeros(3))
        assert obs["sensor_data"]["wrist"]["rgb"].shape == (1, 256, 256, 3)
    finally:
        env.close()


def test_grey_photographs_are_painted_and_the_template_phase_moves_the_table(env):
    """Tints reach the pixels (SAPIEN ignores a textured material's base colour), and the goal image
    is the view from the goal pose: re-rendering with the camera moved there instead of the scene
    gives the same picture around the target."""
    grey = np.asarray(texture_bank().object_grey)
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        if grey[int(obs["extra"]["object_textures"][0, 0])]:
            break
    template = obs["extra"]["template"][0].numpy().astype(np.float64)
    centre = template[12:20, 12:20].reshape(-1, 3)
    assert np.ptp(centre.mean(0)) > 15, "a painted grey photograph is coloured, not grey"
    task = env.unwrapped
    goal = obs["extra"]["goal_camera_pose"]
    for _ in range(60):  # servo the camera itself to the goal pose (true error and height)
        xy = torch.clamp(10 * obs["extra"]["true_error"], -1, 1)
        vz = torch.clamp(30 * obs["extra"]["height_error"][:, None], -1, 1)
        obs, _, terminated, *_ = env.step(torch.cat([xy, vz], -1))
        if bool(terminated[0]):
            break
    assert float(torch.linalg.norm(obs["extra"]["camera_pose"][0, :3] - goal[0, :3])) < 0.004
    task._hide_clutter(torch.arange(1))
    nominal = task.NOMINAL_LIGHT
    task._set_lighting(torch.arange(1), np.array([[nominal[k] for k in ("azimuth", "elevation", "brightness", "diffuse")]]))
    view = task.get_obs()["sensor_data"]["wrist"]["rgb"][0].numpy().astype(np.float64)
    goal_image = obs["extra"]["goal_image"][0].numpy().astype(np.float64)
    # a few pixels of residual camera offset: compare blurred pictures, around the centre
    a, b = (cv2.GaussianBlur(im, (0, 0), 3)[64:192, 64:192] for im in (view, goal_image))
    assert np.abs(a - b).mean() < 12
