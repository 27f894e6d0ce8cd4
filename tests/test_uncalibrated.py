"""The uncalibrated variant of UR5eVisualServo-v1: a camera mount (psi, tilt) and focal length drawn
per episode, the action in the flange frame, and the history-stacked policy state."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from pipeline.data.collect import PROBE_ACTION, DartDemonstrator
from pipeline.demonstrators import ExpertDemonstrator
from pipeline.expert import MinkExpert
from pipeline.perception.base import TemplateMatcher
from pipeline.servo_state import state_layout
from pipeline.rl.augment import image_error_pairs, rotate_image_errors
from pipeline.rl.buffer import Batch
from pipeline.rl.mount_features import MountFeatures
from pipeline.rl.sac import SACAgent, SACConfig
from pipeline.servo_state import ServoStateWrapper, current_step_state
from tasks import ENV_ID
from tasks.ur5e import CAMERA_MOUNT_LINK, CAMERA_OPTICAL_LINK, OPTICAL_TO_CAMERA_LINK
from tasks.visual_servo import mount_rotation

from pictures import is_figure, read_png


@pytest.fixture(scope="module")
def env():
    e = gym.make(ENV_ID, variant="uncalibrated", obs_mode="rgb+segmentation")
    yield e
    e.close()


def target_centroid(obs) -> tuple[np.ndarray, int]:
    seg = obs["sensor_data"]["wrist"]["segmentation"][0, ..., 0].numpy()
    ys, xs = np.nonzero(seg == int(obs["extra"]["target_seg_id"][0]))
    return np.array([xs.mean() + 0.5, ys.mean() + 0.5]), len(xs)


def test_mounts_are_drawn_per_episode_and_the_projection_matches_the_rendered_camera(env):
    mounts = []
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        mount = obs["extra"]["camera_mount"][0].numpy()
        mounts.append(mount)
        assert -180 <= mount[0] <= 180 and 0 <= mount[1] <= 3 and 0.8 <= mount[3] <= 1.25
        centroid, pixels = target_centroid(obs)
        assert pixels > 20, "the target must start in view"
        np.testing.assert_allclose(obs["extra"]["target_pixel"][0].numpy(), centroid, atol=3.0)
        np.testing.assert_array_equal(env.unwrapped.camera_mount[0].numpy(), mount)
    assert len({round(float(m[0]), 3) for m in mounts}) == 6
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(again["extra"]["camera_mount"][0].numpy(), mounts[3])


@pytest.mark.parametrize("psi, direction", [(0.0, (-1, 0)), (90.0, (0, 1)), (180.0, (1, 0)), (-90.0, (0, -1))])
def test_flange_x_velocity_moves_the_target_along_the_predicted_image_axis(psi, direction):
    """The true image x axis is (cos psi, sin psi) of the flange frame, so a flange +x motion is
    (cos psi, -sin psi) in the true camera's axes and the scene moves the opposite way in the image:
    psi = 90 deg sends the target down the image (+y), where the calibrated camera sends it left (-x)."""
    moved = {}
    for k in (1.0, 1.25):
        e = gym.make(ENV_ID, variant="uncalibrated", mount_psi_range=(psi, psi), mount_tilt_max=0.0,
                     focal_factor_range=(k, k))
        obs, _ = e.reset(seed=0)
        for _ in range(2):  # past the PD drives' start-up lag
            obs, *_ = e.step(np.array([1.0, 0.0]))
        before = obs["extra"]["target_pixel"][0].numpy()
        for _ in range(5):
            obs, *_ = e.step(np.array([1.0, 0.0]))
        moved[k] = obs["extra"]["target_pixel"][0].numpy() - before
        e.close()
    unit = moved[1.0] / np.linalg.norm(moved[1.0])
    assert unit @ np.array(direction, dtype=float) > 0.995
    assert 12 < np.linalg.norm(moved[1.0]) < 25  # 5 steps x 5 mm at ~0.29 m depth with f = 222 px: ~19 px
    np.testing.assert_allclose(moved[1.25], 1.25 * moved[1.0], rtol=1e-3)  # the focal factor scales the image


def test_the_privileged_expert_reaches_the_goal_where_the_target_is_centred(env):
    obs, _ = env.reset(seed=4)
    expert = MinkExpert.from_env(env)
    for _ in range(60):
        obs, reward, terminated, truncated, info = env.step(expert(obs))
        if terminated.any():
            break
    assert bool(info["success"][0]) and float(info["px_error"][0]) < 1.0
    centroid, _ = target_centroid(obs)
    np.testing.assert_allclose(centroid, [128, 128], atol=1.5)
    np.testing.assert_allclose(obs["extra"]["camera_pose"][0, :3].numpy(),
                               obs["extra"]["goal_camera_pose"][0, :3].numpy(), atol=2e-3)


def test_the_probing_expert_probes_first_at_every_reset_and_the_probe_reveals_psi(env):
    """The first ``probe_steps`` actions are the noise-free probe (recorded as the label too), then the
    DART expert servoes; the probe moves the target opposite to the flange's x axis seen in the true
    image, -(cos psi, -sin psi) (see the flange-velocity test), so a history holding it identifies psi."""
    policy = DartDemonstrator(ExpertDemonstrator(MinkExpert.from_env(env)), noise=0.3, num_envs=1, probe_steps=2)
    for seed in (5, 6):
        obs, _ = env.reset(seed=seed)
        policy.reset([0], [seed])
        start = obs["extra"]["target_pixel"][0].numpy()
        for _ in range(2):
            executed = policy(obs).numpy()
            np.testing.assert_array_equal(executed, [[PROBE_ACTION, 0.0]])
            np.testing.assert_array_equal(policy.clean, executed)
            obs, *_ = env.step(executed)
        moved = obs["extra"]["target_pixel"][0].numpy() - start
        psi = np.radians(float(obs["extra"]["camera_mount"][0, 0]))
        assert 4 < np.linalg.norm(moved) < 10
        assert moved @ -np.array([np.cos(psi), -np.sin(psi)]) / np.linalg.norm(moved) > 0.98
        executed = policy(obs).numpy()
        assert not np.allclose(policy.clean, [[PROBE_ACTION, 0.0]])  # servoing now, with noise on top
        assert not np.allclose(executed, policy.clean)


def test_turning_the_mount_turns_the_image_errors_the_way_the_augmentation_does():
    """The premise of ``pipeline.rl.augment``: the same scene seen with psi = 0 and psi = 70 deg (no
    tilt) puts the target at image offsets that differ by a turn of theta = -70 deg."""
    offsets = {}
    for psi in (0.0, 70.0):
        e = gym.make(ENV_ID, variant="uncalibrated", mount_psi_range=(psi, psi), mount_tilt_max=0.0,
                     focal_factor_range=(1.0, 1.0))
        obs, _ = e.reset(seed=2)
        offsets[psi] = obs["extra"]["target_pixel"][0].numpy() - 128.0
        e.close()
    assert np.linalg.norm(offsets[0.0]) > 20
    theta = np.radians(-70.0)
    turned = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]]) @ offsets[0.0]
    np.testing.assert_allclose(offsets[70.0], turned, atol=1.5)


def test_mount_rotation_augmentation_turns_every_stacked_error_of_s_and_next_s_by_one_angle():
    """3-axis action, history 1: per step (e_x, e_y, gamma, e_s, a_x, a_y, a_z); only (e_x, e_y) of
    each step turn, all by the transition's angle, in s and s' alike; e_s, gamma, actions stay."""
    error_dims, _ = state_layout(3, history=1)
    pairs = image_error_pairs(error_dims, 3)
    assert pairs.tolist() == [[0, 1], [7, 8]]
    obs, next_obs = torch.randn(64, 14), torch.randn(64, 14)
    batch = Batch(obs=obs, action=torch.randn(64, 3), reward=torch.randn(64), next_obs=next_obs,
                  terminated=torch.zeros(64), is_demo=torch.zeros(64, dtype=torch.bool))
    out = rotate_image_errors(batch, pairs, torch.Generator().manual_seed(1))
    others = [i for i in range(14) if i not in (0, 1, 7, 8)]
    for a, b in ((obs, out.obs), (next_obs, out.next_obs)):
        torch.testing.assert_close(b[:, others], a[:, others])
        for i, j in pairs.tolist():
            torch.testing.assert_close(b[:, [i, j]].norm(dim=-1), a[:, [i, j]].norm(dim=-1))
    angle = lambda v: torch.atan2(v[:, 1], v[:, 0])  # noqa: E731
    turn = [torch.remainder(angle(b[:, [i, j]]) - angle(a[:, [i, j]]), 2 * torch.pi)
            for a, b in ((obs, out.obs), (next_obs, out.next_obs)) for i, j in pairs.tolist()]
    for t in turn[1:]:
        torch.testing.assert_close(t, turn[0], atol=1e-4, rtol=0)
    assert float(turn[0].std()) > 1.0  # the angles vary over the batch (uniform on the circle: std 1.8)
    assert out.action is batch.action and out.reward is batch.reward


def test_mount_features_recover_the_similarity_gain_of_a_lagging_plant():
    """On the plant e(t+1) = e(t) + m (2 a(t) + a(t-1)) / 3 (complex; the arm's lag) a k = 3 history
    gives back m and u = e / m exactly; a history of copies of s(0) (a reset) gives all zeros."""
    m = 0.03 * np.exp(1j * np.radians(130.0))
    e, actions, steps = [0.2 - 0.1j], [0j, 0.8 + 0.3j, -0.5 + 0.9j, 0.7 - 0.6j], []
    for t in range(1, 4):
        e.append(e[-1] + m * (2 * actions[t] + actions[t - 1]) / 3)
    for t in range(4):  # step t: (e_x, e_y, gamma, a_x(t-1), a_y(t-1)), with a(t-1) = actions[t]
        steps += [e[t].real, e[t].imag, 0.9, actions[t].real, actions[t].imag]
    error_dims, action_dims = state_layout(2, history=3)
    features = MountFeatures(error_dims, action_dims, 2)
    out = features(torch.tensor([steps], dtype=torch.float64))[0, 20:].numpy()
    u = e[3] / m
    np.testing.assert_allclose(out, [10 * m.real, 10 * m.imag, u.real / 10, u.imag / 10, 1.0], atol=1e-9)
    reset = torch.tensor([[0.2, -0.1, 0.9, 0.0, 0.0] * 4], dtype=torch.float64)
    np.testing.assert_array_equal(features(reset)[0, 20:].numpy(), np.zeros(5))
    agent = SACAgent(SACConfig(obs_dim=20, error_dims=error_dims, previous_action_dims=action_dims,
                               mount_features=True))
    assert agent.act(np.asarray([steps], np.float32), deterministic=True).shape == (1, 2)
    with pytest.raises(ValueError, match="need a history"):
        MountFeatures(*state_layout(2, history=0), 2)


def test_camera_link_axes_constant_matches_the_urdf(env):
    from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix

    env.reset(seed=0)
    links = env.unwrapped.agent.robot.links_map
    optical = quaternion_to_matrix(links[CAMERA_OPTICAL_LINK].pose.q)[0].double().numpy()
    sapien_camera = quaternion_to_matrix(links[CAMERA_MOUNT_LINK].pose.q)[0].double().numpy()
    np.testing.assert_allclose(optical.T @ sapien_camera, OPTICAL_TO_CAMERA_LINK, atol=1e-5)


def test_mount_rotation_spins_about_the_axis_then_tilts():
    spin = mount_rotation(np.deg2rad(90.0), 0.0, 0.0)
    np.testing.assert_allclose(spin @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    tilted = mount_rotation(0.0, np.deg2rad(3.0), np.deg2rad(30.0))
    assert np.degrees(np.arccos(tilted[2, 2])) == pytest.approx(3.0)
    np.testing.assert_allclose(tilted.T @ tilted, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("kwargs, message", [
    (dict(mount_psi_range=(0.0, 10.0)), "only apply"),
    (dict(variant="uncalibrated", focal_factor_range=(1.2, 1.0)), "focal factor"),
    (dict(variant="hard", control_mode="pd_tool_vel"), "pd_tool_vel_z"),
])
def test_bad_mount_arguments_raise_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        gym.make(ENV_ID, **kwargs)


class _FixedMatcher(TemplateMatcher):
    """A stand-in matcher that reports the simulator's true target pixel."""
    name, estimates_scale = "true_pixel", False

    def __init__(self, task):
        self.task = task

    def prepare(self, templates):
        return templates

    def match_batch(self, images, templates):
        px = self.task._target_pixel
        return torch.cat([px, torch.ones(len(px), 1)], -1)


def test_history_stacks_past_states_oldest_first_and_restarts_at_reset():
    base = gym.make(ENV_ID, variant="uncalibrated")
    env = ServoStateWrapper(base, matcher=_FixedMatcher(base.unwrapped), history=2)
    try:
        assert env.single_state_space.shape == (15,)
        obs, _ = env.reset(seed=0)
        first = obs["state"][0].reshape(3, 5)
        assert torch.equal(first[0], first[2]) and torch.equal(first[1], first[2])
        states = [first[2]]
        for action in ([0.5, 0.0], [0.0, -0.5], [0.2, 0.2]):
            obs, *_ = env.step(np.array(action))
            states.append(obs["state"][0].reshape(3, 5)[2])
            np.testing.assert_allclose(current_step_state(obs["state"], 2)[0, 3:].numpy(), action, atol=1e-6)
        assert torch.equal(obs["state"][0].reshape(3, 5), torch.stack(states[-3:]))
        obs, _ = env.reset(seed=1)
        blocks = obs["state"][0].reshape(3, 5)
        assert torch.equal(blocks[0], blocks[2]) and torch.all(blocks[:, 3:] == 0)
    finally:
        env.close()


def test_episodes_are_binned_by_abs_psi_with_wilson_intervals(tmp_path):
    from pipeline.evaluation import by_psi, by_psi_table
    from pipeline.stats import wilson_interval
    from pipeline.rollout import Episode
    from pipeline.viz import save_psi_plot

    psis = [-175.0, 10.0, -20.0, 45.0, 100.0, 179.9, 180.0, -90.0]
    episodes = [Episode(seed=i, success=abs(p) < 90, final_px_error=float(i), steps_to_threshold=10 + i,
                        camera_mount=np.array([p, 1.0, 0.0, 1.0])) for i, p in enumerate(psis)]
    rows = by_psi(episodes)
    assert [r["episodes"] for r in rows] == [2, 1, 0, 2, 0, 3]
    assert [r["success_rate"] for r in rows if r["episodes"]] == [1.0, 1.0, 0.0, 0.0]
    assert rows[0]["median_steps_to_threshold"] == 11.5 and rows[2]["success_interval"] == (0.0, 1.0)
    low, high = wilson_interval(9, 10)
    assert 0.59 < low < 0.60 and 0.98 < high < 0.99
    assert "150-180" in by_psi_table({"ibvs": rows})
    plot = read_png(save_psi_plot(tmp_path / "by_psi.png", {"ibvs": rows}))
    assert is_figure(plot, 10, 3.8, dpi=120) and plot.std() > 10  # success and steps side by side
    with pytest.raises(ValueError, match="uncalibrated"):
        by_psi([Episode(seed=0)])


def test_a_checkpoint_trained_with_another_history_is_refused_naming_it(env, tmp_path):
    from pipeline.evaluation import make_controller
    from pipeline.rl.sac import SACAgent, SACConfig
    wrapped = ServoStateWrapper(env, matcher=_FixedMatcher(env.unwrapped), history=0)
    path = tmp_path / "agent.pt"
    SACAgent(SACConfig(obs_dim=15, action_dim=2)).save(path)
    with pytest.raises(ValueError, match="--history 2.*gives 5 .--history 0"):
        make_controller("checkpoint", wrapped, checkpoint=path)
    SACAgent(SACConfig(obs_dim=5, action_dim=2)).save(path)
    assert make_controller("checkpoint", wrapped, checkpoint=path) is not None
    SACAgent(SACConfig(obs_dim=7, action_dim=3)).save(path)
    with pytest.raises(ValueError, match="acts on 3 axes"):
        make_controller("checkpoint", wrapped, checkpoint=path)


def test_history_is_part_of_the_dataset_schema_and_checked_against_the_agent(tmp_path):
    import json

    from pipeline.data.schema import default_state_names
    from pipeline.perception import PRESETS
    from pipeline.rl.demos import DemoSettingsError, check_demo_settings

    assert default_state_names(2) == ["e_x", "e_y", "gamma", "a_prev_x", "a_prev_y"]
    names = default_state_names(2, history=2)
    assert names[:5] == ["e_x@t-2", "e_y@t-2", "gamma@t-2", "a_prev_x@t-2", "a_prev_y@t-2"]
    assert names[5] == "e_x@t-1" and names[-5:] == default_state_names(2)
    paper = PRESETS["paper"].to_record()
    settings = dict(variant="uncalibrated", history=2, matcher=paper)
    (tmp_path / "collect_runs.json").write_text(json.dumps([dict(settings=settings)]))
    check_demo_settings(tmp_path, variant="uncalibrated", history=2)
    check_demo_settings(tmp_path, variant="uncalibrated", history=0)  # demo_buffer keeps the last step
    with pytest.raises(ValueError, match="history 2 .demos. vs 3"):
        check_demo_settings(tmp_path, variant="uncalibrated", history=3)
    (tmp_path / "collect_runs.json").write_text(json.dumps([dict(settings=dict(variant="default"))]))
    with pytest.raises(DemoSettingsError, match="collect_demos.py --variant default"):  # a log from before both
        check_demo_settings(tmp_path, variant="default", history=0)


def test_hard_is_the_uncalibrated_mount_on_the_realistic_scenes():
    e = gym.make(ENV_ID, variant="hard", obs_mode="rgb+segmentation")
    try:
        assert e.action_space.shape == (3,)
        for seed in (0, 1):
            obs, _ = e.reset(seed=seed)
            assert {"camera_mount", "start_height", "occluder_cover"} <= set(obs["extra"])
            centroid, pixels = target_centroid(obs)
            if float(obs["extra"]["occluder_cover"][0]) == 0:  # an occluder moves the visible part's centroid
                np.testing.assert_allclose(obs["extra"]["target_pixel"][0].numpy(), centroid, atol=3.0)
            assert pixels > 20
    finally:
        e.close()
