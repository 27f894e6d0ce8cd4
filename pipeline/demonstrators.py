"""Who records the demonstrations: the privileged mink expert, or a demonstrator without privileges.

Every demonstrator is a batched policy returning numpy actions (num_envs, action_dim) in [-1, 1]
(normalised tool-frame velocity, 1 = ``UR5eWristCam.MAX_SPEED``) with ``reset(env_indices, seeds)``:

- ``expert``: the mink IK expert (``pipeline.expert.MinkExpert``). It reads the target's true pose
  and the goal camera pose, which a real lab does not have.
- ``ibvs``: the classic IBVS law a = clip(10 e, -1, 1) on the matcher error e (``pipeline.rollout.
  proportional_policy``), what a lab with a calibrated camera and no learning would run. It sees only
  the policy state s(t). It fails where the matcher does and, with a hidden camera mount, acts in the
  wrong frame.
- ``operator``: a model of a person teleoperating from the wrist image (``OperatorModel``): the same
  law on the matcher error, at a lower gain, seen through a reaction delay, smoothed like an arm
  on a joystick, with hand jitter.

The dataset records what the demonstrator commanded; DART noise (``CollectConfig.noise``) is added
on top of that command when it is executed, whoever the demonstrator is.
"""

from collections import deque
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from pipeline.expert import MinkExpert
from pipeline.rollout import proportional_policy

Demonstrator = Literal["expert", "ibvs", "operator"]
DEMONSTRATORS: tuple[str, ...] = get_args(Demonstrator)

IBVS_GAIN = 10.0
"""The IBVS demonstrator's gain (normalised action per normalised image error; removes ~30 % of the
error per step below saturation), the same as ``evaluate.py --controllers ibvs``."""


@dataclass(frozen=True)
class OperatorModel:
    """A person servoing from the wrist image with a joystick, per control step (10 Hz):

    command(t) = clip(gain * e(t - lag) + N(0, jitter^2), -1, 1) on the matcher error e (what the
    screen shows), and the executed output u(t) = u(t-1) + smoothing * (command(t) - u(t-1)).

    The defaults: half the IBVS gain (people servo cautiously near a target), a 0.2 s visuomotor
    delay (2 steps; human reaction times to a visual cue are 0.15-0.25 s), a first-order response
    with a 0.15 s time constant (smoothing 0.5 per 0.1 s step) and jitter of 5 % of full speed."""

    gain: float = 5.0
    """Normalised action per normalised matcher error (IBVS: 10)."""
    lag_steps: int = 2
    """Reaction delay in control steps (0.1 s each)."""
    smoothing: float = 0.5
    """Share of the gap to the new command closed per step (1: no smoothing)."""
    jitter: float = 0.05
    """Std of the hand's noise on the command (normalised action units)."""

    def __post_init__(self):
        if self.gain <= 0 or self.lag_steps < 0 or not 0 < self.smoothing <= 1 or self.jitter < 0:
            raise ValueError(f"operator model needs gain > 0, lag_steps >= 0, 0 < smoothing <= 1, jitter >= 0; "
                             f"got {self}")


class Operator:
    """``OperatorModel`` as a batched policy; each env's jitter comes from a generator seeded by its
    episode's seed, so an episode depends only on its seed."""

    def __init__(self, model: OperatorModel, num_envs: int, action_dim: int):
        self.model = model
        self.law = proportional_policy(model.gain, error_key="matcher", action_dim=action_dim)
        self.rngs = [np.random.default_rng(0) for _ in range(num_envs)]
        self.seen: list[deque] = [deque(maxlen=model.lag_steps + 1) for _ in range(num_envs)]
        """Per env, the law's output on the last lag_steps + 1 observations (oldest first)."""
        self.output = np.zeros((num_envs, action_dim))

    def reset(self, env_indices: list[int], seeds: list[int]) -> None:
        for i, seed in zip(env_indices, seeds):
            self.rngs[i] = np.random.default_rng(seed)
            self.seen[i].clear()
            self.output[i] = 0.0

    def __call__(self, obs: dict) -> np.ndarray:
        law = self.law(obs).cpu().numpy()
        for i, rng in enumerate(self.rngs):
            self.seen[i].append(law[i])
            delayed = self.seen[i][0] if len(self.seen[i]) > self.model.lag_steps else np.zeros_like(law[i])
            command = np.clip(delayed + rng.normal(0.0, self.model.jitter, size=delayed.shape), -1.0, 1.0)
            self.output[i] += self.model.smoothing * (command - self.output[i])
        return self.output.astype(np.float32)


class IBVSDemonstrator:
    """The IBVS law on the matcher error as a numpy policy (no per-episode state)."""

    def __init__(self, action_dim: int):
        self.law = proportional_policy(IBVS_GAIN, error_key="matcher", action_dim=action_dim)

    def reset(self, env_indices: list[int], seeds: list[int]) -> None:
        pass

    def __call__(self, obs: dict) -> np.ndarray:
        return self.law(obs).cpu().numpy().astype(np.float32)


class ExpertDemonstrator:
    """The privileged mink expert with the demonstrators' interface."""

    def __init__(self, expert: MinkExpert):
        self.expert = expert

    def reset(self, env_indices: list[int], seeds: list[int]) -> None:
        pass

    def __call__(self, obs: dict) -> np.ndarray:
        return self.expert(obs)


def make_demonstrator(name: Demonstrator, env, operator: OperatorModel = OperatorModel()):
    """The demonstrator ``name`` for ``env`` (a servo env, ``pipeline.servo_env``)."""
    num_envs, action_dim = env.unwrapped.num_envs, env.unwrapped.single_action_space.shape[0]
    if name == "expert":
        return ExpertDemonstrator(MinkExpert.from_env(env))
    if name == "ibvs":
        return IBVSDemonstrator(action_dim)
    if name == "operator":
        return Operator(operator, num_envs, action_dim)
    raise ValueError(f"unknown demonstrator {name!r}; choose from {', '.join(DEMONSTRATORS)}")
