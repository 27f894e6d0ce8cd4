"""The one episode loop (collection, training, evaluation, the matching benchmark) and its metrics.

A *policy* maps the env's batched observation dict (torch, leading dim ``num_envs``; with key
``"state"`` on the servo env of ``pipeline.servo_env``) to actions of shape (num_envs, action_dim).
A policy with per-episode state also has ``reset(env_indices, seeds)``, called right after those
envs were reset for those seeds.

``run_episodes(env, policy, seeds)`` keeps every env of a batched env busy: env i runs seed after
seed (partial resets), and finished episodes are yielded in seed order. With one env the loop is
reset(seed) -> (policy, step)* -> yield, and the next reset only happens after the consumer
resumes the generator, so it may use the env in between (training evaluates on it).

Metrics of one episode (design.md "Success"):
- ``success``: the env's success flag at the end (true error below the threshold for the last
  10 steps);
- ``final_px_error``: ||true error|| in pixels at the last step;
- ``final_height_error_cm``: camera z - goal z at the last step (cm; the realistic scenes' v_z);
- ``steps_to_threshold``: the first step (1-based) whose true error was below the threshold,
  ``None`` if never;
- ``episode_return`` and ``length`` (steps).
"""

from dataclasses import dataclass, field
from typing import Callable, Collection, Iterator, Sequence

import numpy as np
import torch

from pipeline.servo_state import SCALE_ACTION_DIM, current_step_state
from tasks.ur5e import HOME_CAMERA_HEIGHT, UR5eWristCam
from tasks.visual_servo import CONTROL_FREQ, wrist_rgb

Policy = Callable[[dict], torch.Tensor]


STEP_FLAGS = ("relocalised", "escalated")
"""Per-env bool obs entries of the servo env (``ServoStateWrapper``) that each episode counts over the
observations its policy acted on (``Episode.<flag>_steps``) and ``summarize`` reports as a share of steps."""


@dataclass
class Episode:
    seed: int
    success: bool = False
    final_px_error: float = float("nan")
    final_height_error_cm: float = float("nan")
    """Camera z - goal z at the last step, cm (0 where the height is fixed)."""
    steps_to_threshold: int | None = None
    episode_return: float = 0.0
    length: int = 0
    frames: list = field(default_factory=list)
    """Per-step records that ``on_step`` callbacks append (collection: dataset frames)."""
    images: list = field(default_factory=list)
    """With ``record``: wrist RGB frames (H, W, 3) uint8, first = after reset."""
    true_px: list = field(default_factory=list)
    """With ``record``: true target centre (x, y) in pixels per recorded image."""
    matched_px: list = field(default_factory=list)
    """With ``record``: matcher peak (x, y) in pixels per recorded image (servo env only)."""
    scores: list = field(default_factory=list)
    height_errors: list = field(default_factory=list)
    """With ``record``, where the task reports it (``extra["height_error"]``, realistic scenes): camera z
    - goal z (m) per recorded image."""
    relocalised: list = field(default_factory=list)
    """With ``record`` and relocalisation on: per recorded image, whether its match is a relocalised place."""
    relocalised_steps: int | None = None
    """Relocalisation on (``obs["relocalised"]``): observations the policy acted on whose match was
    a relocalised place; None where it is off."""
    escalated_steps: int | None = None
    """A cascade matcher (``obs["escalated"]``): observations the policy acted on whose match the
    cascade's first pass left to its second (parts, look-alikes, verification); None otherwise."""
    states: list = field(default_factory=list)
    """Servo env, every episode: the policy state s (obs["state"] row) before each action."""
    actions: list = field(default_factory=list)
    """Servo env, every episode: the action (action_dim,) of each step, in [-1, 1]."""
    px_errors: list = field(default_factory=list)
    """Servo env, every episode: ||true error|| (px) after each step."""
    template: np.ndarray | None = None
    goal_image: np.ndarray | None = None
    """With ``record``: the goal image (H, W, 3) uint8 at reset, where the task has one."""
    final_obs: dict | None = None
    """With ``keep_final_obs``: this env's last observation (leading dim 1, copied)."""
    camera_mount: np.ndarray | None = None
    """Uncalibrated variants: the episode's (psi deg, tilt deg, tilt azimuth deg, focal factor) from
    ``obs["extra"]["camera_mount"]`` at reset; None otherwise."""

    def metrics(self) -> dict:
        flagged = {f"{flag}_steps": getattr(self, f"{flag}_steps") for flag in STEP_FLAGS
                   if getattr(self, f"{flag}_steps") is not None}
        return dict(seed=self.seed, success=self.success, final_px_error=self.final_px_error,
                    final_height_error_cm=self.final_height_error_cm, steps_to_threshold=self.steps_to_threshold,
                    episode_return=self.episode_return, length=self.length, **flagged)


@dataclass
class Step:
    """One control step of one env, as ``on_step`` callbacks receive it. ``obs`` (before the
    action), ``action``, ``info`` and ``next_obs`` are the batched tensors; ``env_index`` is the row."""
    episode: Episode
    env_index: int
    obs: dict
    action: torch.Tensor
    reward: float
    terminated: bool
    truncated: bool
    info: dict
    next_obs: dict

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


def _row(tree, i: int):
    if isinstance(tree, dict):
        return {k: _row(v, i) for k, v in tree.items()}
    return tree[i:i + 1].clone() if isinstance(tree, torch.Tensor) else tree


def _record(episode: Episode, obs: dict, i: int):
    episode.images.append(wrist_rgb(obs)[i].cpu().numpy())
    episode.true_px.append(obs["extra"]["target_pixel"][i].cpu().numpy())
    if "matched_px" in obs:
        episode.matched_px.append(obs["matched_px"][i].cpu().numpy())
        episode.scores.append(float(obs["state"][i, 2]))
    if "relocalised" in obs:
        episode.relocalised.append(bool(obs["relocalised"][i]))
    if "height_error" in obs["extra"]:
        episode.height_errors.append(float(obs["extra"]["height_error"][i]))


def run_episodes(env, policy: Policy, seeds: Sequence[int], on_step: Callable[[Step], None] | None = None,
                 record: bool | Collection[int] = False, max_steps: int | None = None,
                 keep_final_obs: bool = False) -> Iterator[Episode]:
    """Roll out one episode per seed on all envs of ``env``; yield them in seed order.

    Args:
        on_step: called after every env step of every running episode (``Step``).
        record: keep images and pixel positions per step (``Episode.images`` ...) for pictures: of
            every episode (``True``) or of the episodes whose seeds are given.
        max_steps: end an episode after this many steps even if the env has not (the episode is
            then neither terminated nor truncated by the env; ``length`` says where it stopped).
        keep_final_obs: keep each episode's last observation (``Episode.final_obs``).
    """
    num_envs = getattr(env.unwrapped, "num_envs", 1)
    pending = list(seeds)[::-1]
    running: dict[int, Episode] = {}
    finished: dict[int, Episode] = {}
    order = list(seeds)
    next_to_yield = 0
    obs = None
    recording: set[int] = set()  # env indices whose running episode is recorded

    def start(indices: list[int]):
        nonlocal obs
        starting = [pending.pop() for _ in indices]
        if num_envs == 1:
            obs, _ = env.reset(seed=starting[0])
        else:
            reset_obs, _ = env.reset(seed=starting, options={"env_idx": indices})
            obs = reset_obs
        for i, seed in zip(indices, starting):
            episode = running[i] = Episode(seed=seed)
            if "camera_mount" in obs["extra"]:
                episode.camera_mount = obs["extra"]["camera_mount"][i].cpu().numpy()
            recording.discard(i)
            if record is True or (record and seed in record):
                recording.add(i)
                episode.template = obs["extra"]["template"][i].cpu().numpy()
                if "goal_image" in obs["extra"]:
                    episode.goal_image = obs["extra"]["goal_image"][i].cpu().numpy()
                _record(episode, obs, i)
        if hasattr(policy, "reset"):
            policy.reset(indices, starting)

    if pending:
        start(list(range(min(num_envs, len(pending)))))
    while running:
        action = policy(obs)
        next_obs, reward, terminated, truncated, info = env.step(action)
        ended = []
        for i, episode in list(running.items()):
            episode.length += 1
            episode.episode_return += float(reward[i])
            if episode.steps_to_threshold is None and bool(info["within_threshold"][i]):
                episode.steps_to_threshold = episode.length
            step = Step(episode, i, obs, action, float(reward[i]), bool(terminated[i]), bool(truncated[i]), info,
                        next_obs)
            if on_step is not None:
                on_step(step)
            if "matched_px" in obs:  # the servo env's trace: what the policy saw and did (viz.save_action_trace)
                episode.states.append(obs["state"][i].cpu().numpy())
                episode.actions.append(action[i].cpu().numpy())
                episode.px_errors.append(float(info["px_error"][i]))
            for flag in STEP_FLAGS:
                if flag in obs:
                    setattr(episode, f"{flag}_steps", (getattr(episode, f"{flag}_steps") or 0) + bool(obs[flag][i]))
            if i in recording:
                _record(episode, next_obs, i)
            if step.done or (max_steps is not None and episode.length >= max_steps):
                episode.success = bool(info["success"][i])
                episode.final_px_error = float(info["px_error"][i])
                episode.final_height_error_cm = 100 * float(info["height_error"][i])
                if keep_final_obs:
                    episode.final_obs = _row(next_obs, i)
                finished[episode.seed] = running.pop(i)
                ended.append(i)
        obs = next_obs
        while next_to_yield < len(order) and order[next_to_yield] in finished:
            yield finished.pop(order[next_to_yield])
            next_to_yield += 1
        restart = ended[:len(pending)]
        if restart:
            start(restart)


def run_episode(env, policy: Policy, seed: int, **kwargs) -> Episode:
    """One seeded episode (``run_episodes`` with a single seed; same keyword arguments)."""
    return next(run_episodes(env, policy, [seed], **kwargs))


def summarize(episodes: list[Episode]) -> dict:
    """Success rate, median final pixel error, median steps to threshold, mean return and length;
    per ``STEP_FLAGS`` entry the episodes counted (relocalisation on, a cascade matcher), the share of
    their steps it marked (``<flag>_step_share``) and the number of episodes with at least one
    (``episodes_<flag>``)."""
    steps = [e.steps_to_threshold for e in episodes if e.steps_to_threshold is not None]
    flagged = {}
    for flag in STEP_FLAGS:
        counted = [(getattr(e, f"{flag}_steps"), e.length) for e in episodes if getattr(e, f"{flag}_steps") is not None]
        if counted:
            flagged[f"{flag}_step_share"] = sum(n for n, _ in counted) / max(1, sum(length for _, length in counted))
            flagged[f"episodes_{flag}"] = sum(n > 0 for n, _ in counted)
    return dict(
        episodes=len(episodes),
        success_rate=float(np.mean([e.success for e in episodes])) if episodes else float("nan"),
        median_final_px_error=float(np.median([e.final_px_error for e in episodes])) if episodes else float("nan"),
        median_steps_to_threshold=float(np.median(steps)) if steps else None,
        mean_return=float(np.mean([e.episode_return for e in episodes])) if episodes else float("nan"),
        mean_length=float(np.mean([e.length for e in episodes])) if episodes else float("nan"),
        **flagged,
    )


HEIGHT_GAIN = 0.3 / (UR5eWristCam.MAX_SPEED / CONTROL_FREQ)
"""Action per metre of height error: removes 30 % of it per 10 Hz step below saturation (60 /m)."""
SCALE_GAIN = HOME_CAMERA_HEIGHT * HEIGHT_GAIN
"""Action per unit of log-scale error e_s (18): at the goal height z* a small e_s is a height error
of about -z* e_s, so this is HEIGHT_GAIN in image terms."""


def proportional_policy(gain: float = 10.0, error_key: str = "true", action_dim: int = 2,
                        scale_gain: float = SCALE_GAIN) -> Policy:
    """Classic IBVS proportional law a = clip(gain * e, -1, 1) on the true error (``"true"``) or on
    the matcher error e = the first two entries of s(t) (``"matcher"``; s(t) is the last per-step
    block of a history-stacked state with ``action_dim`` action axes). With the camera looking
    straight down, the nominal interaction matrix for an image-plane translation is a positive
    multiple of the identity, so the law needs no Jacobian; ``gain`` 10 removes ~30% of the error per
    step below saturation. With an uncalibrated mount it is the same law, acting in the flange frame.

    With a 3-axis action v_z moves the camera along its optical axis (+: down, toward the table):
    the matcher law adds a_z = -scale_gain * e_s (e_s = log sigma - log sigma* < 0: the target looks
    smaller than at the goal, so the camera is too high and goes down); the true law uses the height
    error instead, a_z = HEIGHT_GAIN * (camera z - goal z) in metres."""

    if action_dim not in (2, SCALE_ACTION_DIM):
        raise ValueError(f"the IBVS law drives 2 or {SCALE_ACTION_DIM} action axes, not {action_dim}")

    def policy(obs: dict) -> torch.Tensor:
        if error_key == "true":
            error = obs["extra"]["true_error"]
            axial = HEIGHT_GAIN * obs["extra"]["height_error"][:, None] if action_dim == SCALE_ACTION_DIM else None
        else:
            state = current_step_state(obs["state"], action_dim)
            error = state[:, :2]
            axial = -scale_gain * state[:, 3:4] if action_dim == SCALE_ACTION_DIM else None
        action = gain * error if axial is None else torch.cat([gain * error, axial], -1)
        return torch.clamp(action, -1.0, 1.0)
    return policy
