"""The matcher-based policy state s(t) = (e_x, e_y, gamma, a(t-1)) over the servo task."""

import cv2
import gymnasium as gym
import numpy as np
import pytest
import torch

import tasks
from pipeline.perception import PRESETS, make_matcher
from pipeline.servo_state import ServoStateWrapper, scale_matcher_problem
from pipeline.perception.weights import seed_mobilenet_v2


class DiscWorld(gym.Env):
    """A stand-in for the task: a red disc (radius 9 px at the goal) on grey that moves opposite to
    the camera action; with 3 action axes v_z > 0 (towards the table) enlarges it by 10 % per unit
    step. ``fail`` is raised at step ``fail_step``. Same obs layout, same reward constants."""

    E_THRESH, FAIL_RETURN, SIZE, RADIUS = 0.1, -200.0, 96, 9.0

    def __init__(self, fail_step: int = 5, action_dim: int = 2, start_radius: float = RADIUS):
        self.num_envs, self.device, self.fail_step = 1, torch.device("cpu"), fail_step
        self.action_dim, self.start_radius = action_dim, start_radius
        self.single_action_space = gym.spaces.Box(-1, 1, (action_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1, 1, (1, action_dim), np.float32)
        image = gym.spaces.Box(0, 255, (1, self.SIZE, self.SIZE, 3), np.uint8)
        self.observation_space = gym.spaces.Dict({"sensor_data": gym.spaces.Dict({"wrist": gym.spaces.Dict(
            {"rgb": image})}), "extra": gym.spaces.Dict({"goal_image": image})})

    def _draw(self, centre, radius: float) -> torch.Tensor:
        image = np.full((self.SIZE, self.SIZE, 3), 128, np.uint8)
        cv2.circle(image, (int(round(8 * (centre[0] - 0.5))), int(round(8 * (centre[1] - 0.5)))), int(round(8 * radius)),
                   (200, 30, 30), -1, cv2.LINE_AA, shift=3)
        return torch.from_numpy(image)[None]

    def _obs(self) -> dict:
        goal = self._draw((self.SIZE / 2, self.SIZE / 2), self.RADIUS)
        return {"sensor_data": {"wrist": {"rgb": self._draw(self.centre, self.radius)}},
                "extra": {"goal_image": goal, "template": goal[:, 32:64, 32:64]}}

    def reset(self, *, seed=None, options=None):
        self.centre, self.radius, self.steps = np.array([80.0, 30.0]), self.start_radius, 0
        return self._obs(), {}

    def step(self, action):
        action = np.asarray(action, dtype=float).reshape(self.action_dim)
        self.centre -= 12 * action[:2]
        if self.action_dim == 3:
            self.radius *= 1.1 ** action[2]
        self.steps += 1
        fail = torch.tensor([self.steps >= self.fail_step])
        return self._obs(), torch.tensor([-1.0]), fail, torch.tensor([False]), {"fail": fail}


@pytest.fixture(scope="module")
def servo_env():
    seed_mobilenet_v2()
    env = ServoStateWrapper(gym.make(tasks.ENV_ID, num_distractors=4))
    yield env
    env.close()


def test_state_after_reset(servo_env):
    obs, _ = servo_env.reset(seed=0)
    state = obs["state"]
    assert state.shape == (1, 5) and state.dtype == torch.float32
    assert servo_env.observation_space["state"].shape == (1, 5) and servo_env.single_state_space.shape == (5,)
    torch.testing.assert_close(servo_env.desired_feature, torch.tensor([[128.0, 128.0]]), atol=1.0, rtol=0)
    torch.testing.assert_close(state[:, :2], obs["extra"]["true_error"], atol=0.03, rtol=0)
    assert 0.5 < state[0, 2] <= 1.0
    assert (state[:, 3:] == 0).all()
    assert obs["sensor_data"]["wrist"]["rgb"].shape == (1, 256, 256, 3)  # the task's obs is kept


def test_previous_action_is_the_applied_clipped_action(servo_env):
    servo_env.reset(seed=1)
    obs, *_ = servo_env.step(torch.tensor([[2.0, -0.25]]))
    torch.testing.assert_close(obs["state"][:, 3:], torch.tensor([[1.0, -0.25]]))


def test_proportional_control_on_the_matcher_state_succeeds(servo_env):
    obs, _ = servo_env.reset(seed=0)
    for _ in range(40):
        obs, reward, terminated, truncated, info = servo_env.step((3 * obs["state"][:, :2]).clamp(-1, 1))
        if terminated.any() or truncated.any():
            break
    assert bool(info["success"]) and float(info["px_error"]) < 0.1 * 128


def test_matcher_reward_follows_the_matcher_error_and_fail_return():
    env = ServoStateWrapper(DiscWorld(fail_step=5), matcher=make_matcher("pixel_ncc"), reward_source="matcher")
    obs, _ = env.reset()
    torch.testing.assert_close(obs["state"][:, :2], torch.tensor([[32.0, -18.0]]) / 128, atol=0.02, rtol=0)
    rewards = []
    for _ in range(5):
        obs, reward, *_ = env.step(torch.tensor([[0.0, 0.0]]))
        rewards.append(float(reward))
    assert rewards[:4] == [-1.0] * 4 and sum(rewards) == DiscWorld.FAIL_RETURN

    env.reset()
    for _ in range(4):  # proportional steps bring the disc to the centre: reward 0 there
        obs, reward, *_ = env.step((8 * obs["state"][:, :2]).clamp(-1, 1))
    assert torch.linalg.norm(obs["state"][:, :2]) < DiscWorld.E_THRESH and float(reward) == 0.0


def test_unknown_reward_source_is_refused():
    with pytest.raises(ValueError, match="reward_source"):
        ServoStateWrapper(DiscWorld(), matcher=make_matcher("pixel_ncc"), reward_source="oracle")


@pytest.fixture(scope="module")
def hncc():
    seed_mobilenet_v2()
    return make_matcher("scale")


def test_three_axis_state_holds_the_log_scale_error(hncc):
    env = ServoStateWrapper(DiscWorld(fail_step=50, action_dim=3, start_radius=DiscWorld.RADIUS / 1.25), matcher=hncc)
    obs, _ = env.reset()
    assert obs["state"].shape == (1, 7) and env.single_state_space.shape == (7,)  # e_x, e_y, gamma, e_s, a(t-1)
    assert abs(float(obs["state"][0, 3]) - np.log(1 / 1.25)) < 0.08  # the disc looks 1.25x smaller than at the goal
    torch.testing.assert_close(obs["state"][:, :2], torch.tensor([[32.0, -18.0]]) / 128, atol=0.02, rtol=0)
    for _ in range(2):  # two unit steps towards the table: the disc grows by 1.1^2 = 1.21
        obs, *_ = env.step(torch.tensor([[0.0, 0.0, 1.0]]))
    assert abs(float(obs["state"][0, 3]) - np.log(1.21 / 1.25)) < 0.08
    torch.testing.assert_close(obs["state"][:, 4:], torch.tensor([[0.0, 0.0, 1.0]]))


def test_ibvs_drives_the_height_from_the_scale_error(hncc):
    from pipeline.rollout import proportional_policy
    env = ServoStateWrapper(DiscWorld(fail_step=50, action_dim=3, start_radius=DiscWorld.RADIUS / 1.25), matcher=hncc)
    policy = proportional_policy(8.0, error_key="matcher", action_dim=3)
    obs, _ = env.reset()
    first = policy(obs)
    assert float(first[0, 2]) > 0  # the disc looks smaller than at the goal: towards the table
    for _ in range(12):
        obs, *_ = env.step(policy(obs))
    assert abs(float(obs["state"][0, 3])) < 0.05 and torch.linalg.norm(obs["state"][:, :2]) < DiscWorld.E_THRESH


def test_three_axis_state_needs_a_scale_estimating_matcher():
    with pytest.raises(ValueError, match="estimates scale"):
        ServoStateWrapper(DiscWorld(action_dim=3), matcher=make_matcher("pixel_ncc"))
    with pytest.raises(ValueError, match=r"'scale\(scales=\(1.0,\)\)' does not"):  # one template scale: sigma is always 1
        ServoStateWrapper(DiscWorld(action_dim=3), matcher=make_matcher(PRESETS["scale"].replace(scales=(1.0,))))


def test_scale_matcher_problem_names_the_scale_presets_and_the_matcher():
    problem = scale_matcher_problem(3, "paper", False)
    assert "needs a matcher that estimates scale (scale, robust, robust_cascade); 'paper' does not" in problem
    assert scale_matcher_problem(3, "robust", True) is None
    assert scale_matcher_problem(2, "paper", False) is None  # a 2-axis state has no e_s
