"""Recording demonstrations: seeded episodes on the (possibly parallel) servo env.

An episode runs the servo env (task + matcher state, ``pipeline.servo_env``), asks the
demonstrator (``pipeline.demonstrators``: the privileged mink expert by default) for its action,
executes it with optional DART noise, and keeps per frame the wrist image, the goal image, s(t), the
privileged truth, the demonstrator's (noise-free) action and what the step returned. With
``num_envs > 1`` the env runs that many worker processes (one simulator and matcher each);
episodes are yielded in seed order and each depends only on its seed, so a dataset depends only
on the seeds, not on the number of envs. The caller alone writes the dataset.
"""

from dataclasses import asdict, dataclass, field
from functools import partial
from typing import Iterator, Literal

import numpy as np
import torch

from pipeline.data.schema import goal_image_from_obs, truth_from_obs, wrist_image_from_obs
from pipeline.distributed import connect, ray_episodes
from pipeline.demonstrators import Demonstrator, OperatorModel, make_demonstrator
from pipeline.expert import inject_noise
from pipeline.perception.config import MatcherPreset, matcher_config
from pipeline.recipes import RECIPES
from pipeline.rollout import Episode, Step, run_episodes
from pipeline.servo_env import make_servo_env
from pipeline.servo_state import scale_settings
from tasks import Variant
from tasks.visual_servo import CONTROL_MODES, variant_action_dim


@dataclass(frozen=True)
class CollectConfig:
    """What defines a recorded frame (checked again on ``--resume``). The defaults are the default
    variant's recipe; ``for_variant`` gives another variant's (``pipeline.recipes.RECIPES``)."""

    matcher: MatcherPreset = RECIPES["default"].matcher
    """Matcher preset that produces ``observation.state`` (``perception.config.PRESETS``)."""
    variant: Variant = "default"
    """Task variant (``tasks.VARIANTS``)."""
    demonstrator: Demonstrator = "expert"
    """Who demonstrates (``pipeline.demonstrators``): ``expert`` (privileged mink IK), ``ibvs`` (the IBVS
    law on the matcher error; its failed episodes are kept, ``next.success`` marks them) or
    ``operator`` (a teleoperating person's model, ``--operator.*``)."""
    operator: OperatorModel = field(default_factory=OperatorModel)
    """The ``operator`` demonstrator's gain, reaction delay, smoothing and jitter."""
    noise: float = RECIPES["default"].noise
    """DART noise std on the executed action (normalised action units, 1 = max speed); the
    demonstrator's own action is what is recorded."""
    num_distractors: int = 4
    """Distractor objects per scene."""
    control_mode: Literal["pd_tool_vel", "pd_tool_vel_z"] | None = None
    """``pd_tool_vel`` (v_x, v_y) or ``pd_tool_vel_z`` (v_x, v_y, v_z); None: the variant's own
    (``tasks.visual_servo.CONTROL_MODES``)."""
    history: int = RECIPES["default"].history
    """Past per-step states stacked into ``observation.state`` (``ServoStateWrapper``; the schema's
    state names say so, ``pipeline.data.schema.default_state_names``)."""
    probe_steps: int = RECIPES["default"].probe_steps
    """Steps at each episode's start in which the demonstrator probes instead of servoing: it applies
    (and records) ``PROBE_ACTION``, without noise, so a policy that sees a history can tell the
    camera mount from the image motion before the first servo step (uncalibrated variants; 0: none)."""
    relocalise: int = RECIPES["default"].relocalise
    """Where the match registers weakly on the goal image, the matcher's best K places are registered
    too and the best one is the match (``ServoStateWrapper``; 3-axis variants, whose e_s comes from the
    goal registration; 0: off)."""

    @classmethod
    def for_variant(cls, variant: str, **overrides) -> "CollectConfig":
        """``variant``'s recipe (``RECIPES``), then ``overrides``."""
        recipe = RECIPES[variant]
        return cls(**{"variant": variant, "matcher": recipe.matcher, "noise": recipe.noise, "history": recipe.history,
                      "probe_steps": recipe.probe_steps, "relocalise": recipe.relocalise, **overrides})

    @property
    def num_axes(self) -> int:
        """Action size of the collected data (2 or 3)."""
        return variant_action_dim(self.variant, self.control_mode)

    def data_settings(self) -> dict:
        """The settings that define what a recorded frame means (all of them): a resumed collection
        must use the dataset's (``DemoWriter(settings=...)``)."""
        settings = asdict(self)
        if self.demonstrator != "operator":
            del settings["operator"]
        return settings | scale_settings(self.num_axes, self.relocalise) | dict(
            matcher=matcher_config(self.matcher).to_record(),
            control_mode=self.control_mode or CONTROL_MODES[self.variant])


PROBE_ACTION = 1.0
"""The probe: full speed along the action's x axis (normalised units). From rest the arm moves the
target by ~2.4 px in the first step's image and more in the next (the velocity loop lags by about a
step), against ~0.2 px of matcher jitter; one 2-D image displacement fixes the mount's rotation and
focal factor (a similarity of the image plane)."""


class DartDemonstrator:
    """A demonstrator (``pipeline.demonstrators``) as the collection's batched policy: returns the
    executed (DART-noisy) action and keeps the demonstrator's own in ``clean`` for the dataset. Each
    env's noise comes from a generator seeded by its episode's seed, so an episode's noise depends only
    on its seed. The first ``probe_steps`` steps of an episode apply the probe
    (``CollectConfig.probe_steps``) as both the clean and the executed action."""

    def __init__(self, demonstrator, noise: float, num_envs: int, probe_steps: int = 0):
        if probe_steps < 0:
            raise ValueError(f"probe_steps must be >= 0, got {probe_steps}")
        self.demonstrator, self.noise, self.probe_steps = demonstrator, noise, probe_steps
        self.rngs = [np.random.default_rng(0) for _ in range(num_envs)]
        self.steps = np.zeros(num_envs, dtype=int)
        """Actions taken since each env's reset."""
        self.clean = None

    def reset(self, env_indices: list[int], seeds: list[int]) -> None:
        for i, seed in zip(env_indices, seeds):
            self.rngs[i] = np.random.default_rng(seed)
            self.steps[i] = 0
        self.demonstrator.reset(env_indices, seeds)

    def __call__(self, obs: dict) -> torch.Tensor:
        self.clean = self.demonstrator(obs)
        executed = [inject_noise(self.clean[i:i + 1], self.noise, rng) for i, rng in enumerate(self.rngs)]
        executed = np.concatenate(executed)
        probing = self.steps < self.probe_steps
        if probing.any():
            self.clean = self.clean.copy()
            self.clean[probing] = executed[probing] = 0.0
            self.clean[probing, 0] = executed[probing, 0] = PROBE_ACTION
        self.steps += 1
        return torch.as_tensor(executed)


def make_dart_demonstrator(env, config: "CollectConfig") -> DartDemonstrator:
    """The collection policy of ``config`` for ``env`` (one per env; a module-level function, so Ray can
    ship it)."""
    return DartDemonstrator(make_demonstrator(config.demonstrator, env, config.operator), config.noise,
                            env.unwrapped.num_envs, config.probe_steps)


def make_demo_env(config: CollectConfig, num_envs: int = 1):
    return make_servo_env(config.matcher, variant=config.variant, num_envs=num_envs,
                          num_distractors=config.num_distractors, control_mode=config.control_mode,
                          history=config.history, relocalise=config.relocalise)


def _keep_frame(policy: DartDemonstrator):
    def on_step(step: Step) -> None:
        i = step.env_index
        step.episode.frames.append(dict(
            image=wrist_image_from_obs(step.obs, i), goal_image=goal_image_from_obs(step.obs, i),
            state=step.obs["state"][i].cpu().numpy(), truth=truth_from_obs(step.obs, i), action=policy.clean[i],
            reward=step.reward, done=step.done, truncated=step.truncated and not step.terminated,
            success=bool(step.info["success"][i])))
    return on_step


def demonstration_episodes(seeds: list[int], config: CollectConfig, num_envs: int = 1,
                    ray_address: str | None = None) -> Iterator[Episode]:
    """Yield one recorded ``Episode`` per seed (``frames``: the dataset rows), in seed order, from
    ``num_envs`` parallel envs, or from ``num_envs`` Ray workers when ``ray_address`` is given
    (``"local"``, ``"auto"`` or ``HOST:PORT``; see ``pipeline.distributed``)."""
    if ray_address is not None:

        connect(ray_address, num_cpus=num_envs)
        policy = partial(make_dart_demonstrator, config=config)
        yield from ray_episodes(seeds, partial(make_demo_env, config), policy, _keep_frame, num_workers=num_envs)
        return
    env = make_demo_env(config, num_envs)
    try:
        policy = make_dart_demonstrator(env, config)
        yield from run_episodes(env, policy, seeds, on_step=_keep_frame(policy))
    finally:
        env.close()
