"""``LeRobotServoEnv``: one servo scene (task + matcher state) with lerobot's observation layout.

Observations (unbatched numpy, as lerobot's ``preprocess_observation`` reads them):
``pixels = {"wrist": (S, S, 3) uint8, "goal": (S, S, 3) uint8}`` (the wrist image and the goal
image, resized to S = ``image_size`` px with ``resize_image``) and ``agent_pos`` = s(t), the
matcher state (float32, ``pipeline.data.schema.default_state_names``). No privileged truth is
observed. Actions: (num_axes,) in [-1, 1] (``pipeline.data.schema``). ``info["is_success"]``: the
task's success flag (true error below the threshold for the last 10 steps, which ends the episode);
``info["px_error"]``: ||true error|| in px (256-px image). Every finished episode is appended to
``episodes`` as ``pipeline.rollout.Episode.metrics()`` (seed, success, final_px_error, ...), so a
lerobot evaluation reports what ``scripts/evaluate.py`` does.
"""

import cv2
import gymnasium as gym
import numpy as np
import torch

from pipeline.data.schema import DEFAULT_TASK
from pipeline.rollout import Episode
from pipeline.servo_env import make_servo_env
from tasks.ur5e import WRIST_CAMERA_SIZE
from tasks.visual_servo import wrist_rgb


def resize_image(image: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (size, size, 3) uint8 (area averaging; the image itself at its own size)."""
    if image.shape[0] == size and image.shape[1] == size:
        return image
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)


def lerobot_observation(obs: dict, image_size: int, env_index: int = 0) -> dict:
    """One env of a servo-env observation (``pipeline.servo_env``, batched torch) as lerobot's raw
    env observation: ``pixels`` (wrist, goal at ``image_size`` px) and ``agent_pos`` (s(t))."""
    wrist = wrist_rgb(obs)[env_index].cpu().numpy().astype(np.uint8)
    goal = obs["extra"]["goal_image"][env_index].cpu().numpy().astype(np.uint8)
    return {"pixels": {"wrist": resize_image(wrist, image_size), "goal": resize_image(goal, image_size)},
            "agent_pos": obs["state"][env_index].cpu().numpy().astype(np.float32)}


class LeRobotServoEnv(gym.Env):
    """UR5eVisualServo-v1 with the matcher state, one scene, in lerobot's observation layout (module docstring).

    Args:
        variant, matcher, history, relocalise: the servo env's (``pipeline.servo_env.make_servo_env``;
            None: the variant's recipe).
        image_size: side of the observed images (px); the camera renders 256.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    MAX_EPISODE_STEPS = 200

    def __init__(self, variant: str = "default", matcher: str | None = None, history: int = 0,
                 relocalise: int | None = None, image_size: int = WRIST_CAMERA_SIZE, render_mode: str = "rgb_array"):
        self.servo = make_servo_env(matcher, variant=variant, history=history, relocalise=relocalise)
        self.image_size, self.render_mode = image_size, render_mode
        self.task = self.task_description = DEFAULT_TASK
        image = gym.spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8)
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Dict({"wrist": image, "goal": image}),
            "agent_pos": self.servo.single_state_space})
        self.action_space = self.servo.unwrapped.single_action_space
        self.episodes: list[dict] = []
        """``Episode.metrics()`` of every finished episode, in order."""
        self._episode: Episode | None = None
        self._obs = None

    def reset(self, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._obs, _ = self.servo.reset(seed=seed)
        self._episode = Episode(seed=seed)
        return lerobot_observation(self._obs, self.image_size), {"is_success": False}

    def step(self, action):
        action = torch.as_tensor(np.asarray(action, dtype=np.float32).reshape(1, -1))
        self._obs, reward, terminated, truncated, info = self.servo.step(action)
        episode = self._episode
        episode.length += 1
        episode.episode_return += float(reward[0])
        if episode.steps_to_threshold is None and bool(info["within_threshold"][0]):
            episode.steps_to_threshold = episode.length
        terminated, truncated = bool(terminated[0]), bool(truncated[0])
        success, px_error = bool(info["success"][0]), float(info["px_error"][0])
        if terminated or truncated:
            episode.success, episode.final_px_error = success, px_error
            episode.final_height_error_cm = 100 * float(info["height_error"][0])
            self.episodes.append(episode.metrics())
        return (lerobot_observation(self._obs, self.image_size), float(reward[0]), terminated, truncated,
                {"is_success": success, "px_error": px_error})

    def render(self) -> np.ndarray:
        """The current wrist image (256 x 256 x 3 uint8)."""
        return wrist_rgb(self._obs)[0].cpu().numpy()

    def close(self):
        self.servo.close()
