"""The one place that builds the servo env the pipeline runs on: the task plus the matcher state.

``make_servo_env(matcher, variant=..., num_envs=N)`` returns an env whose ``reset``/``step`` take
and give batched torch tensors (leading dim ``num_envs``) in ManiSkill's observation layout plus
``obs["state"]`` (the policy state s(t), see ``ServoStateWrapper``) and ``obs["matched_px"]`` -
or, with ``observation="pixels"``, ``obs["pixels"]`` and ``obs["state"]`` = a(t-1) for the
end-to-end pixel agent (``pipeline.pixel_state.PixelStateWrapper``; no matcher runs) - and
that never resets by itself: callers reset finished envs with ``reset(seed=[...],
options={"env_idx": [...]})`` (``pipeline.rollout.run_episodes`` does).

- ``physx_cpu``, ``num_envs == 1``: ``ServoStateWrapper`` over the ManiSkill env.
- ``physx_cpu``, ``num_envs > 1``: ManiSkill's CPU sim holds one scene per process, so
  ``CPUProcessVectorEnv`` runs ``num_envs`` worker processes, each with its own simulator AND its
  own matcher (the whole ``num_envs == 1`` env), so matching runs in parallel and every episode
  is computed exactly as it would be alone: results depend on the seeds, not on ``num_envs``.
- ``physx_cuda``: one ManiSkill env simulating and rendering all scenes on the GPU, wrapped once;
  the matcher then runs batched on the GPU.
"""

import signal
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

import tasks
from pipeline.perception import make_matcher
from pipeline.perception.config import MatcherConfig, matcher_config
from pipeline.pixel_state import PixelStateWrapper
from pipeline.recipes import RECIPES
from pipeline.servo_state import DEFAULT_SCALE_SOURCE, ServoStateWrapper
from tasks.ur5e import UR5eWristCam
from tasks.visual_servo import CONTROL_MODES, UR5eVisualServoEnv

SIM_BACKENDS = ("physx_cpu", "physx_cuda")
OBSERVATIONS = ("matcher", "pixels")


def make_servo_env(matcher: MatcherConfig | str | None = None, *, variant: str = "default", num_envs: int = 1,
                   sim_backend: str = "physx_cpu", num_distractors: int = 4, reward_source: str = "true",
                   obs_mode: str = "rgb", matcher_device: str | None = None, observation: str = "matcher",
                   image_size: int = 64, history: int = 0, scale_source: str = DEFAULT_SCALE_SOURCE,
                   relocalise: int | None = None, **task_kwargs):
    """The servo task with the matcher state, or with pixels (see the module docstring).

    Args:
        matcher: a ``MatcherConfig`` or a preset's name (``perception.config.PRESETS``); None: the
            variant's recipe's (``pipeline.recipes.RECIPES``).
        variant: task variant (``tasks.VARIANTS``).
        num_envs: parallel scenes.
        sim_backend: ``physx_cpu`` or ``physx_cuda``.
        num_distractors, obs_mode, **task_kwargs: passed to the task (``gym.make``).
        reward_source: ``"true"`` (task reward) or ``"matcher"`` (Eq. 4 on the matcher's error).
        matcher_device: torch device of the deep matcher (default: ``cuda`` on the GPU backend).
        observation: ``"matcher"`` (``ServoStateWrapper``) or ``"pixels"`` (``PixelStateWrapper``;
            ``matcher`` is then unused).
        image_size: side of the downsampled images with ``observation="pixels"``.
        history: past per-step states stacked into ``obs["state"]`` (``ServoStateWrapper``; 0: s(t) alone).
        scale_source: where the 3-axis state's e_s comes from (``servo_state.SCALE_SOURCES``).
        relocalise: places the goal registration checks when the match registers weakly
            (``ServoStateWrapper``; None: ``servo_state.default_relocalise``, 0: off).
    """
    if observation not in OBSERVATIONS:
        raise ValueError(f"observation must be one of {OBSERVATIONS}, got {observation!r}")
    if observation == "pixels" and (reward_source != "true" or relocalise):
        raise ValueError("observation='pixels' runs no matcher, so reward_source must be 'true' and relocalise "
                         "unset or 0")
    if variant not in CONTROL_MODES:
        raise ValueError(f"unknown variant {variant!r}; choose from {tuple(CONTROL_MODES)}")
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if sim_backend not in SIM_BACKENDS:
        raise ValueError(f"sim_backend must be one of {SIM_BACKENDS}, got {sim_backend!r}")
    matcher = matcher_config(matcher or RECIPES[variant].matcher)
    kwargs = dict(matcher=matcher, variant=variant, num_distractors=num_distractors, reward_source=reward_source,
                  obs_mode=obs_mode, observation=observation, image_size=image_size, history=history,
                  scale_source=scale_source, relocalise=relocalise, **task_kwargs)
    if sim_backend == "physx_cpu" and num_envs > 1:
        return CPUProcessVectorEnv(num_envs, **kwargs)
    device = matcher_device or ("cuda" if sim_backend == "physx_cuda" else None)
    return _wrapped_task(num_envs=num_envs, sim_backend=sim_backend, matcher_device=device, **kwargs)


def _wrapped_task(matcher: MatcherConfig, reward_source: str, matcher_device: str | None = None,
                  observation: str = "matcher",
                  image_size: int = 64, history: int = 0, scale_source: str = DEFAULT_SCALE_SOURCE,
                  relocalise: int | None = None, **task_kwargs):

    env = gym.make(tasks.ENV_ID, **task_kwargs)
    if observation == "pixels":
        return PixelStateWrapper(env, image_size)
    return ServoStateWrapper(env, matcher=make_matcher(matcher, device=matcher_device or "cpu"),
                             reward_source=reward_source, history=history, scale_source=scale_source,
                             relocalise=relocalise)


class _UnbatchedServoEnv(CPUGymWrapper):
    """A one-scene servo env as plain numpy, unbatched, for a vector-env worker process."""

    def __init__(self, env: ServoStateWrapper | PixelStateWrapper):
        super().__init__(env)
        added = ({"pixels": env.single_pixels_space} if isinstance(env, PixelStateWrapper)
                 else {"matched_px": gym.spaces.Box(-np.inf, np.inf, (2,), dtype=np.float32)})
        self.observation_space = gym.spaces.Dict({
            **self.base_env.single_observation_space.spaces, "state": env.single_state_space, **added})


def _make_worker_env(kwargs: dict) -> _UnbatchedServoEnv:
    # Ctrl-C reaches the whole process group: the parent alone decides what to stop and when.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)  # one core per worker: the workers are the parallelism
    return _UnbatchedServoEnv(_wrapped_task(num_envs=1, sim_backend="physx_cpu", **kwargs))


def _to_torch(tree: Any) -> Any:
    if isinstance(tree, dict):
        return {k: _to_torch(v) for k, v in tree.items() if not k.startswith("_")}
    return torch.as_tensor(np.asarray(tree))


class CPUProcessVectorEnv(gym.Env):
    """``num_envs`` one-scene servo envs (task + matcher) in worker processes, behind the batched
    torch interface of ``make_servo_env``.

    It is its own ``unwrapped`` and carries what callers read from the task (``E_THRESH``,
    ``FAIL_RETURN``, ``control_freq``, ``single_action_space``, ``agent.MAX_SPEED``) and, like
    ``ServoStateWrapper``, ``single_state_space``."""

    def __init__(self, num_envs: int, **env_kwargs):

        self.num_envs = num_envs
        self.E_THRESH, self.FAIL_RETURN = UR5eVisualServoEnv.E_THRESH, UR5eVisualServoEnv.FAIL_RETURN
        self.agent = UR5eWristCam
        # "spawn": a forked child cannot use the Vulkan instance its parent already created.
        self.vec = gym.vector.AsyncVectorEnv([partial(_make_worker_env, env_kwargs)] * num_envs, context="spawn",
                                             autoreset_mode=gym.vector.AutoresetMode.DISABLED)
        self.control_freq = self.vec.get_attr("control_freq")[0]
        self.single_state_space = self.vec.single_observation_space["state"]
        self.single_action_space = self.vec.single_action_space
        self.single_observation_space = self.vec.single_observation_space
        self.action_space = self.vec.action_space
        self.observation_space = self.vec.observation_space
        self.device = torch.device("cpu")

    def reset(self, seed=None, options: dict | None = None):
        options = dict(options or {})
        env_idx = options.pop("env_idx", None)
        if isinstance(seed, int):
            seed = [seed + i for i in range(self.num_envs)]
        if env_idx is not None:
            mask = np.zeros(self.num_envs, dtype=bool)
            mask[np.asarray(env_idx, dtype=int)] = True
            options["reset_mask"] = mask
            if seed is not None and len(seed) != self.num_envs:  # seeds given for the reset envs only
                full = [None] * self.num_envs
                for i, s in zip(np.flatnonzero(mask), seed):
                    full[i] = s
                seed = full
        obs, info = self.vec.reset(seed=seed, options=options or None)
        return _to_torch(obs), _to_torch(info)

    def step(self, action):
        action = np.asarray(torch.as_tensor(action).cpu(), dtype=np.float32)
        obs, reward, terminated, truncated, info = self.vec.step(action)
        return (_to_torch(obs), torch.as_tensor(reward, dtype=torch.float32), torch.as_tensor(terminated),
                torch.as_tensor(truncated), _to_torch(info))

    def close(self):
        self.vec.close()
