"""The policy state s(t) = (e_x, e_y, gamma, a(t-1)) (paper Eq. 3) as a wrapper over the servo task.

On reset the wrapper prepares each env's template once (``matcher.prepare``) and matches it in the
env's goal image: that peak is the desired feature s* (paper 4.1: the peak on the goal image is
not always at its centre). Each step it matches the template in the wrist image:

    e = (matched centre - s*) / 128      (normalised by the half image size, x right, y down)
    gamma = the matcher's score (NCC peak for the NCC matchers)
    a(t-1) = the action just applied, clipped to [-1, 1] as the task does (zeros after reset)

and returns the task's obs dict plus ``obs["state"]``: float32 (num_envs, 3 + action_dim), and
``obs["matched_px"]``: the raw match (x, y) in pixels (NaN when lost), for pictures.
A lost match (classical matchers only: NaN) keeps that env's previous e and sets gamma = 0.

With a 3-axis action (v_x, v_y, v_z; the task's ``pd_tool_vel_z``) the state also holds the scale
error, after gamma: s(t) = (e_x, e_y, gamma, e_s, a(t-1)) with

    e_s = log(sigma) - log(sigma*)       sigma = the matched scale (the target's size in the image
                                         over its size in the template), sigma* = the same on the
                                         goal image; e_s < 0: the target looks smaller than at the
                                         goal, i.e. the camera is farther away

which needs a matcher that estimates scale (``estimates_scale``, e.g. the ``scale`` preset). Where
sigma comes from is ``scale_source``: ``"goal_registration"`` (the default) registers the wrist image
on the goal image about the matched centres (``goal_registration.GoalRegistration``: then sigma* = 1,
and e_s is the matcher's where the registration cannot be made, the target near the image border);
``"matcher"`` takes the matcher's own scale estimate. The 2-axis state is unchanged.
**Relocalisation** (``relocalise=K``, goal registration only; default ``RELOCALISE_PLACES`` there,
0 = off): where the registration about the match scores below ``RELOCALISE_BELOW`` (or cannot be
made), the matcher's best K places (``match_with_places``: the same pass as the match) are
registered too, and the best one replaces the match (its x, y, fused score as gamma, and its
registered e_s) if it scores at least ``RELOCALISE_BELOW`` and ``RELOCALISE_MARGIN`` above the
match. The target sits in a rigid scene that the goal image shows around it, so a 193 px window
tells it from a look-alike that the 32 px template cannot (docs/design.md, "Relocalisation").
A match that jumps more than ``RELOCALISE_JUMP_PX`` from the last step's is checked too: the place
nearest the last match (within that distance) is kept unless the jump registers ``RELOCALISE_MARGIN``
better, so two places that score alike cannot take turns (a look-alike that won every other step
held IBVS in a two-step cycle on held-out episode 1,000,073; docs/design.md, "Relocalisation").
With it on, ``obs["relocalised"]`` (num_envs,) bool marks the envs whose match this observation
was replaced. With a cascade matcher (``robust_cascade``), ``obs["escalated"]`` (num_envs,) bool marks the
envs whose match the cascade's first pass did not decide (``HierarchicalNCCMatcher.last_escalated``):
the steps that paid for its second pass.

**History** (``history=k``, default 0): ``obs["state"]`` stacks the last k+1 per-step states, oldest
first, s(t-k), ..., s(t-1), s(t) (so the current one, with a(t-1) last, stays at the end); right after
a reset the past slots hold copies of s(0). The pairs (change of e, a) it holds are what identifies
how an action moves the image when the camera mount is unknown (variant ``uncalibrated``).
``current_step_state`` takes s(t) back out.

``reward_source="true"`` keeps the task's reward (computed from the true projected target);
``"matcher"`` recomputes Eq. 4 from the matcher's error (-1 while ||e|| >= E_THRESH, else 0), as
the paper literally states, keeping the task's rule that a failed episode's return is FAIL_RETURN.
"""

import math

import gymnasium as gym
import numpy as np
import torch

from pipeline.perception import DEFAULT_MATCHER, PRESETS, TemplateMatcher, make_matcher
from pipeline.perception.base import TemplateContext
from pipeline.perception.goal_registration import GoalRegistration
from tasks.visual_servo import TEMPLATE_BOX

HALF_IMAGE_PX = 128.0
SCALE_ACTION_DIM = 3
"""Action size (v_x, v_y, v_z) at which the state gains the scale error e_s."""
REWARD_SOURCES = ("true", "matcher")
SCALE_SOURCES = ("goal_registration", "matcher")
"""Where e_s's sigma comes from (3-axis actions): the goal-image registration or the matcher's estimate."""
DEFAULT_SCALE_SOURCE = "goal_registration"
RELOCALISE_PLACES = 8
"""Places relocalisation checks by default (3-axis states with the goal registration)."""
RELOCALISE_BELOW = 0.6
"""Registration NCC below which the match is checked against other places, and that a place must reach."""
RELOCALISE_MARGIN = 0.1
"""How much better than the match's (NaN: -inf) a place's registration must score to replace it."""
RELOCALISE_JUMP_PX = 16.0
"""A match farther than this (px) from the last step's has to register ``RELOCALISE_MARGIN`` better than
the place nearest the last match (the camera moves the image about 2 px a step at full speed)."""


def goal_contexts(goal_images: torch.Tensor) -> TemplateContext:
    """The task's templates' pictures: (B, H, W, 3) uint8 goal images, each template its centre crop
    (``TEMPLATE_BOX``)."""
    return TemplateContext(goal_images, torch.tensor(TEMPLATE_BOX, dtype=torch.float32,
                                                     device=goal_images.device).expand(len(goal_images), 4))


def default_relocalise(action_dim: int, scale_source: str = DEFAULT_SCALE_SOURCE) -> int:
    """Places checked by relocalisation unless told otherwise: ``RELOCALISE_PLACES`` for 3-axis
    states whose e_s comes from the goal registration, else 0 (off; it needs the registration)."""
    return RELOCALISE_PLACES if action_dim == SCALE_ACTION_DIM and scale_source == "goal_registration" else 0


SCALE_PRESETS = tuple(name for name, config in PRESETS.items() if config.estimates_scale)
"""The matcher presets that estimate scale, as a 3-axis state's e_s needs."""


def scale_matcher_problem(action_dim: int, name: str, estimates_scale: bool) -> str | None:
    """Why matcher ``name`` (``estimates_scale``: whether it does) cannot give the state of an
    ``action_dim``-axis action, or None where it can."""
    if action_dim != SCALE_ACTION_DIM or estimates_scale:
        return None
    return (f"a {SCALE_ACTION_DIM}-axis action (v_z) puts the scale error in the state, which needs a matcher that "
            f"estimates scale ({', '.join(SCALE_PRESETS)}); {name!r} does not: pass --matcher with one of them")


def relocalise_problem(action_dim: int, scale_source: str, relocalise: int | None) -> str | None:
    """Why ``relocalise`` places cannot be checked on the state of an ``action_dim``-axis action
    whose e_s comes from ``scale_source``, or None where they can (or None/0 asks for nothing)."""
    if not relocalise:
        return None
    if relocalise < 0:
        return f"relocalise={relocalise}: the number of places checked must be >= 0 (0 turns it off)"
    if action_dim != SCALE_ACTION_DIM or scale_source != "goal_registration":
        state = ("a 2-axis state (no e_s)" if action_dim != SCALE_ACTION_DIM
                 else f"a 3-axis state whose e_s comes from scale_source={scale_source!r}")
        return (f"relocalise={relocalise} registers places on the goal image, which only 3-axis states with "
                f"scale_source='goal_registration' have (variants realistic, hard); this is {state}: use 0 (off)")
    return None


def scale_settings(action_dim: int, relocalise: int | None = None) -> dict:
    """What a recorded or trained state of an ``action_dim``-axis action depends on besides the
    matcher: for 3-axis states ``scale_source`` (``DEFAULT_SCALE_SOURCE``) and ``relocalise`` (None:
    ``default_relocalise``); ``{}`` for 2-axis ones (no e_s, no registration)."""
    if action_dim != SCALE_ACTION_DIM:
        return {}
    return {"scale_source": DEFAULT_SCALE_SOURCE,
            "relocalise": default_relocalise(action_dim) if relocalise is None else relocalise}


def state_layout(action_dim: int, history: int = 0) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Where s(t) holds (the error to the goal: e_x, e_y[, e_s]; a(t-1)) for an ``action_dim``-axis
    action, for every one of the ``history`` + 1 stacked steps (oldest first; the error entries in
    the order e_x, e_y[, e_s] per step). Both are zero with the camera at rest at the goal; gamma
    (entry 2 of each step) is not."""
    with_scale = action_dim == SCALE_ACTION_DIM
    step = step_state_size(action_dim)
    error = (0, 1, 3) if with_scale else (0, 1)
    action = tuple(range(step - action_dim, step))
    return (tuple(k * step + i for k in range(history + 1) for i in error),
            tuple(k * step + i for k in range(history + 1) for i in action))


def step_state_size(action_dim: int) -> int:
    """Length of one per-step state s(t): e (2), gamma, e_s with a 3-axis action, a(t-1)."""
    return 3 + (action_dim == SCALE_ACTION_DIM) + action_dim


def current_step_state(state: torch.Tensor, action_dim: int) -> torch.Tensor:
    """s(t) from a (possibly history-stacked) policy state (N, (k + 1) * step_state_size)."""
    return state[:, -step_state_size(action_dim):]


class ServoStateWrapper(gym.Wrapper):
    """Adds the matcher-based policy state to the (batched, torch) ``UR5eVisualServo-v1`` obs."""

    def __init__(self, env: gym.Env, matcher: TemplateMatcher | str = DEFAULT_MATCHER, reward_source: str = "true",
                 history: int = 0, scale_source: str = DEFAULT_SCALE_SOURCE, relocalise: int | None = None):
        super().__init__(env)
        if reward_source not in REWARD_SOURCES:
            raise ValueError(f"reward_source must be one of {REWARD_SOURCES}, got {reward_source!r}")
        if scale_source not in SCALE_SOURCES:
            raise ValueError(f"scale_source must be one of {SCALE_SOURCES}, got {scale_source!r}")
        if history < 0:
            raise ValueError(f"history must be >= 0 (past per-step states stacked into the state), got {history}")
        self.history = history
        self.matcher = make_matcher(matcher) if isinstance(matcher, str) else matcher
        self.reward_source = reward_source
        task = env.unwrapped
        self.num_envs, self.device = task.num_envs, task.device
        self.e_thresh, self.fail_return = task.E_THRESH, task.FAIL_RETURN
        self.action_dim = task.single_action_space.shape[0]
        self.with_scale = self.action_dim == SCALE_ACTION_DIM
        problem = scale_matcher_problem(self.action_dim, self.matcher.name, self.matcher.estimates_scale)
        if problem:
            raise ValueError(problem)
        self.reports_escalation = getattr(self.matcher, "cascade", None) is not None
        """Whether the obs carries ``escalated`` (module docstring)."""
        low = np.array([-2.0, -2.0, -1.0] + [-1.0] * self.with_scale + [-1.0] * self.action_dim, dtype=np.float32)
        low = np.tile(low, history + 1)
        self.single_state_space = gym.spaces.Box(low, -low, dtype=np.float32)
        """Bounds of one env's state: e in [-2, 2] (matched centre and s* both lie in the image), gamma,
        e_s (a log scale ratio) and a in [-1, 1], per stacked step."""
        self.observation_space = gym.spaces.Dict({
            **env.observation_space.spaces,
            "state": gym.spaces.Box(np.tile(low, (self.num_envs, 1)), np.tile(-low, (self.num_envs, 1)), dtype=np.float32),
            "matched_px": gym.spaces.Box(-np.inf, np.inf, (self.num_envs, 2), dtype=np.float32),
            **({"relocalised": gym.spaces.MultiBinary(self.num_envs)} if relocalise else {}),
            **({"escalated": gym.spaces.MultiBinary(self.num_envs)} if self.reports_escalation else {}),
        })
        self._templates = None
        self.desired_feature = torch.zeros(self.num_envs, 2, device=self.device)
        """s* in pixels of the wrist image, per env."""
        self.desired_log_scale = torch.zeros(self.num_envs, device=self.device)
        """log sigma* (the matched scale on the goal image), per env; used with a 3-axis action."""
        self.registration = GoalRegistration() if self.with_scale and scale_source == "goal_registration" else None
        if relocalise is None:
            relocalise = default_relocalise(self.action_dim, scale_source)
        problem = relocalise_problem(self.action_dim, scale_source, relocalise)
        if problem is None and relocalise and not hasattr(self.matcher, "match_with_places"):
            problem = (f"relocalise={relocalise} needs a matcher that returns its best places (match_with_places: "
                       f"the fused presets: {SCALE_PRESETS}), not {self.matcher.name!r}; 0 turns it off")
        if problem:
            raise ValueError(problem)
        self.relocalise = relocalise
        self.relocalised = 0
        """Matches replaced by a better-registered place since the wrapper was made."""
        self._last_match = torch.full((self.num_envs, 2), math.nan, device=self.device)
        """The match (px) of each env's last observation with relocalisation on; NaN after a reset."""
        self._goals = None
        self._log_scale_error = torch.zeros(self.num_envs, device=self.device)
        self._error = torch.zeros(self.num_envs, 2, device=self.device)
        self._previous_action = torch.zeros(self.num_envs, self.action_dim, device=self.device)
        self._matcher_return = torch.zeros(self.num_envs, device=self.device)
        self._recent = torch.zeros(self.num_envs, history + 1, len(low) // (history + 1), device=self.device)
        """The last history + 1 per-step states, oldest first (used with ``history`` > 0)."""

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        env_idx = (options or {}).get("env_idx")
        reset = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        reset[torch.as_tensor(env_idx, device=self.device).long() if env_idx is not None else slice(None)] = True
        goal_images = obs["extra"]["goal_image"]
        self._templates = self.matcher.prepare_in_context(obs["extra"]["template"], goal_contexts(goal_images))
        goal_match = self._match(goal_images)
        self.desired_feature = torch.where(reset[:, None], goal_match[:, :2], self.desired_feature)
        if self.with_scale:
            self.desired_log_scale = torch.where(reset, goal_match[:, 3].log(), self.desired_log_scale)
            if self.registration is not None:
                self._goals = self.registration.prepare(goal_images)
            self._log_scale_error[reset] = 0
        self._error[reset] = 0
        self._last_match[reset] = math.nan
        self._previous_action[reset] = 0
        self._matcher_return[reset] = 0
        return self._with_state(obs, reset), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        applied = torch.as_tensor(action, dtype=torch.float32, device=self.device).clamp(-1, 1)
        self._previous_action = applied.expand(self.num_envs, self.action_dim).clone()
        obs = self._with_state(obs)
        if self.reward_source == "matcher":
            reward = self._matcher_reward(info["fail"])
        return obs, reward, terminated, truncated, info

    def _match(self, images: torch.Tensor) -> torch.Tensor:
        """(num_envs, 3) (x, y, score), or (num_envs, 4) with the scale when the state needs it."""
        match = self.matcher.match_with_scale if self.with_scale else self.matcher.match_batch
        return match(images, self._templates).to(self.device)

    def _with_state(self, obs: dict, reset: torch.Tensor | None = None) -> dict:
        """Adds ``state`` and ``matched_px``; ``reset`` (num_envs,) bool marks envs just reset, whose
        history restarts from copies of s(0) (None: a step)."""
        wrist = obs["sensor_data"]["wrist"]["rgb"]
        if self.relocalise:
            match, places = self.matcher.match_with_places(wrist, self._templates, self.relocalise)
            match = match.to(self.device)
        else:
            match = self._match(wrist)
        if self.reports_escalation:
            obs["escalated"] = self.matcher.last_escalated.to(self.device)
        registered = None
        if self.registration is not None:
            registered, registration_score = self.registration.log_scale(wrist, self._goals, match[:, :2],
                                                                         self.desired_feature)
            if self.relocalise:
                match, registered, obs["relocalised"] = self._relocalised(wrist, match, places, registered,
                                                                          registration_score)
                self._last_match = match[:, :2].to(self._last_match).clone()
            registered = registered.to(self.device)
        error = (match[:, :2] - self.desired_feature) / HALF_IMAGE_PX
        found = torch.isfinite(error).all(-1)
        self._error = torch.where(found[:, None], error, self._error)
        score = torch.where(found, match[:, 2], 0.0)
        parts = [self._error, score[:, None]]
        if self.with_scale:
            log_scale_error = match[:, 3].log() - self.desired_log_scale
            if registered is not None:
                log_scale_error = torch.where(torch.isfinite(registered), registered, log_scale_error)
            self._log_scale_error = torch.where(found, log_scale_error, self._log_scale_error)
            parts.append(self._log_scale_error[:, None])
        state = torch.cat([*parts, self._previous_action], -1).float()
        if self.history:
            if reset is None:
                self._recent = torch.cat([self._recent[:, 1:], state[:, None]], 1)
            else:  # envs that were not reset did not move: their history stays as it is
                self._recent[reset] = state[reset, None].expand(-1, self.history + 1, -1)
            state = self._recent.flatten(1)
        obs["state"] = state
        obs["matched_px"] = match[:, :2]
        return obs

    def _relocalised(self, images: torch.Tensor, match: torch.Tensor, places: list[torch.Tensor],
                     registered: torch.Tensor, score: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``match`` (num_envs, 4) and its registered log sigma (num_envs,), with each weakly registered
        env's match replaced by a better-registered one of its ``places`` ((K, 3) x, y px, fused score),
        and each jumped one by the place nearest its last match unless the jump registers better (module
        docstring); and (num_envs,) bool: which were replaced."""
        replaced = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        weak = ~(score >= RELOCALISE_BELOW)  # NaN is weak
        jumped = torch.linalg.norm(match[:, :2].to(self._last_match) - self._last_match, dim=-1) > RELOCALISE_JUMP_PX
        checked = (weak | jumped.to(weak.device)).nonzero().flatten().tolist()  # NaN distances do not jump
        if not checked:
            return match, registered, replaced
        match, registered = match.clone(), registered.clone()
        for k in checked:
            current = float(score[k]) if torch.isfinite(score[k]) else -math.inf
            tries = []
            if jumped[k]:  # the place nearest the last match, unless the jump registers better
                distance = torch.linalg.norm(places[k][:, :2].to(self._last_match) - self._last_match[k], dim=-1)
                nearest = int(distance.argmin())
                if distance[nearest] <= RELOCALISE_JUMP_PX:
                    tries.append((places[k][nearest:nearest + 1], current - RELOCALISE_MARGIN))
            if weak[k]:  # any place that registers better
                tries.append((places[k], current + RELOCALISE_MARGIN))
            for candidates, bar in tries:
                log_sigma, scores = self.registration.log_scale_about_places(images[k], self._goals[k],
                                                                             candidates[:, :2], self.desired_feature[k])
                best = int(torch.nan_to_num(scores, nan=-math.inf).argmax())
                if scores[best] >= RELOCALISE_BELOW and scores[best] > bar:
                    match[k, :3] = candidates[best].to(match)
                    registered[k] = log_sigma[best]
                    replaced[k] = True
                    break
        self.relocalised += int(replaced.sum())
        return match, registered, replaced

    def _matcher_reward(self, fail: torch.Tensor) -> torch.Tensor:
        """Eq. 4 on the matcher's error; a failing step brings the episode's return to FAIL_RETURN."""
        reward = torch.where(torch.linalg.norm(self._error, dim=-1) < self.e_thresh, 0.0, -1.0)
        reward = torch.where(fail, self.fail_return - self._matcher_return, reward)
        self._matcher_return += reward
        return reward
