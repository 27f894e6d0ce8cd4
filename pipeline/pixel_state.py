"""The end-to-end pixel agent's observation, as a wrapper over the servo task (no matcher runs).

Adds to the task's obs dict (batched torch, leading dim ``num_envs``):

    obs["pixels"]  uint8 (num_envs, 6, S, S): the wrist image and the episode's goal image (the
                   picture the template is cut from, target at its centre, nominal light), each
                   area-downsampled from 256 x 256 to S x S, channels RGB RGB
    obs["state"]   float32 (num_envs, action_dim): a(t-1), the action just applied, clipped to
                   [-1, 1] as the task does (zeros after reset)

so the pixel agent gets what ``ServoStateWrapper`` hands the matcher (the wrist frame, the
template's source image and a(t-1)) and nothing it computes. The goal image is downsampled once
per reset. The reward is the task's (true error), as for the matcher-state agent by default.
"""

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F

from tasks.visual_servo import wrist_rgb


def downsample(images: torch.Tensor, size: int) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, size, size) uint8 by area averaging (exact box means when H is
    a multiple of ``size``), rounded."""
    x = images.permute(0, 3, 1, 2).float()
    return F.interpolate(x, size=(size, size), mode="area").round_().to(torch.uint8)


class PixelStateWrapper(gym.Wrapper):
    """Adds ``obs["pixels"]`` and the a(t-1) ``obs["state"]`` to the (batched, torch) servo task's obs."""

    def __init__(self, env: gym.Env, image_size: int = 64):
        super().__init__(env)
        task = env.unwrapped
        self.num_envs, self.device, self.image_size = task.num_envs, task.device, image_size
        self.action_dim = task.single_action_space.shape[0]
        self.single_state_space = gym.spaces.Box(-1.0, 1.0, (self.action_dim,), dtype=np.float32)
        """a(t-1) of one env."""
        self.single_pixels_space = gym.spaces.Box(0, 255, (6, image_size, image_size), dtype=np.uint8)
        """Wrist and goal images of one env, channels first."""
        self.observation_space = gym.spaces.Dict({
            **env.observation_space.spaces,
            "state": gym.spaces.Box(-1.0, 1.0, (self.num_envs, self.action_dim), dtype=np.float32),
            "pixels": gym.spaces.Box(0, 255, (self.num_envs, 6, image_size, image_size), dtype=np.uint8),
        })
        self._goal = torch.zeros(self.num_envs, 3, image_size, image_size, dtype=torch.uint8, device=self.device)
        self._previous_action = torch.zeros(self.num_envs, self.action_dim, device=self.device)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        env_idx = (options or {}).get("env_idx")
        reset = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        reset[torch.as_tensor(env_idx, device=self.device).long() if env_idx is not None else slice(None)] = True
        goal = downsample(obs["extra"]["goal_image"], self.image_size)
        self._goal = torch.where(reset[:, None, None, None], goal, self._goal)
        self._previous_action[reset] = 0
        return self._with_pixels(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        applied = torch.as_tensor(action, dtype=torch.float32, device=self.device).clamp(-1, 1)
        self._previous_action = applied.expand(self.num_envs, self.action_dim).clone()
        return self._with_pixels(obs), reward, terminated, truncated, info

    def _with_pixels(self, obs: dict) -> dict:
        obs["pixels"] = torch.cat([downsample(wrist_rgb(obs), self.image_size), self._goal], 1)
        obs["state"] = self._previous_action.clone()
        return obs
