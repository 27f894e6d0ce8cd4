"""Evaluating controllers on held-out seeds, all on the same matcher-state env.

Controllers (``make_controller``):
- ``checkpoint``: a trained SAC agent, deterministic (mean) action on s(t); with ``trim`` its rest
  point moved to the goal (``pipeline.rl.rest_point.TrimmedPolicy``); or a lerobot policy, where the
  checkpoint is a ``lerobot-train`` ``pretrained_model`` folder (``pipeline.lerobot_policy``);
- ``expert``: the privileged mink expert (reads the true goal pose);
- ``ibvs``: the classic proportional IBVS law on the matcher's error, a = clip(k e, -1, 1) (the
  nominal interaction matrix; on the uncalibrated variants it acts in the flange frame; with a
  3-axis action the matcher's scale error drives v_z, ``rollout.proportional_policy``);
- ``broyden``: uncalibrated IBVS, the image Jacobian probed and then estimated online with Broyden
  updates from the same matcher error (``pipeline.broyden``);
- ``random``: uniform random actions.

Held-out seeds start at ``EVAL_SEED_OFFSET`` so they never overlap demo (0, 1, ...) or training
seeds (``TRAIN_SEED_OFFSET`` + ...).
"""

from functools import partial
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from pipeline.broyden import BroydenIBVS
from pipeline.distributed import ray_episodes
from pipeline.expert import MinkExpert
from pipeline.lerobot_policy import LeRobotPolicy, is_lerobot_checkpoint
from pipeline.rl.rest_point import TrimmedPolicy
from pipeline.rl.sac import SACAgent
from pipeline.rollout import Episode, Policy, proportional_policy, run_episodes, summarize
from pipeline.servo_state import goal_contexts, step_state_size
from pipeline.stats import wilson_interval
from pipeline.viz import pick_frames, save_action_trace, save_match_explanations, save_servo_strip
from tasks.ur5e import WRIST_CAMERA_SIZE
from tasks.visual_servo import TEMPLATE_BOX, UR5eVisualServoEnv

EVAL_SEED_OFFSET = 1_000_000
TRAIN_SEED_OFFSET = 500_000
CONTROLLERS = ("checkpoint", "expert", "ibvs", "broyden", "random")


def agent_policy(agent) -> Policy:
    """Deterministic SAC policy on the agent's input (``obs["state"]``; the pixel agent adds ``obs["pixels"]``)."""
    def policy(obs: dict) -> torch.Tensor:
        return torch.as_tensor(agent.act_on(obs, deterministic=True), dtype=torch.float32)
    return policy


def make_controller(name: str, env, checkpoint: Path | None = None, ibvs_gain: float = 10.0,
                    seed: int = 0, trim: bool = False) -> Policy:
    if name == "checkpoint":
        if checkpoint is not None and is_lerobot_checkpoint(checkpoint):
            if trim:
                raise ValueError(f"{checkpoint} is a lerobot policy: --trim applies to SAC agents only")
            return LeRobotPolicy(checkpoint, env)
        if checkpoint is None or not Path(checkpoint).is_file():
            raise FileNotFoundError(f"--checkpoint {checkpoint} is not a file; train one with scripts/train_sac.py")
        agent = SACAgent.load(checkpoint)
        check_state_size(agent, env, checkpoint)
        return TrimmedPolicy(agent) if trim else agent_policy(agent)
    if name == "expert":
        expert = MinkExpert.from_env(env)
        return lambda obs: torch.as_tensor(expert(obs))
    if name == "ibvs":
        action_dim = env.unwrapped.single_action_space.shape[0]
        return proportional_policy(ibvs_gain, error_key="matcher", action_dim=action_dim)
    if name == "broyden":
        return BroydenIBVS(env.unwrapped.num_envs, env.unwrapped.single_action_space.shape[0])
    if name == "random":
        generator = torch.Generator().manual_seed(seed)
        dim = env.unwrapped.single_action_space.shape[0]
        return lambda obs: torch.rand(env.unwrapped.num_envs, dim, generator=generator) * 2 - 1
    raise ValueError(f"unknown controller {name!r}; choose from {CONTROLLERS}")


def check_state_size(agent, env, checkpoint: Path) -> None:
    """Refuse a checkpoint whose state size is not the env's, naming the ``--history`` it was trained with."""
    action_dim = env.unwrapped.single_action_space.shape[0]
    step = step_state_size(action_dim)
    env_size = env.single_state_space.shape[0]
    if agent.cfg.action_dim != action_dim:
        raise ValueError(f"{checkpoint} acts on {agent.cfg.action_dim} axes, this env on {action_dim}: evaluate it "
                         f"on the variant / control mode it was trained on")
    if agent.cfg.obs_dim != env_size:
        trained = f"--history {agent.cfg.obs_dim // step - 1}" if agent.cfg.obs_dim % step == 0 else "another state"
        raise ValueError(f"{checkpoint} takes a {agent.cfg.obs_dim}-entry state ({trained}), this env gives "
                         f"{env_size} (--history {env_size // step - 1}); pass the history it was trained with")


def evaluate(env, policy: Policy, num_episodes: int, seed_offset: int = EVAL_SEED_OFFSET,
             desc: str | None = None, record_first: bool = False) -> tuple[dict, list[Episode]]:
    """Run ``num_episodes`` held-out episodes (seeds ``seed_offset + i``, on all of ``env``'s
    parallel envs); returns (summary, episodes in seed order). ``record_first`` keeps the first
    episode's images for pictures."""
    seeds = [seed_offset + i for i in range(num_episodes)]
    episodes = list(tqdm(run_episodes(env, policy, seeds, record={seed_offset} if record_first else False),
                         total=num_episodes, desc=desc,
                         unit="episode", leave=False, disable=desc is None))
    return summarize(episodes), episodes


def ibvs_actions(episode: Episode, gain: float = 10.0) -> np.ndarray:
    """(T, A) actions of the IBVS law (``proportional_policy`` on the matcher error) on the states
    an episode's policy saw (``Episode.states``), step by step: the reference its actions are drawn
    against (``viz.save_action_trace``)."""
    actions = np.stack(episode.actions)
    law = proportional_policy(gain, error_key="matcher", action_dim=actions.shape[1])
    return law({"state": torch.from_numpy(np.stack(episode.states))}).numpy()


def save_action_picture(path: Path, name: str, episodes: list[Episode], ibvs_gain: float = 10.0) -> Path:
    """``viz.save_action_trace`` of the first failed episode (else the first): the controller's
    actions beside the IBVS law's on the same matcher states, and the true error (px)."""

    episode = next((e for e in episodes if not e.success), episodes[0])
    outcome = "success" if episode.success else f"failed, final error {episode.final_px_error:.1f} px"
    return save_action_trace(path, np.stack(episode.actions), ibvs_actions(episode, ibvs_gain),
                             np.array(episode.px_errors), UR5eVisualServoEnv.E_THRESH * WRIST_CAMERA_SIZE / 2,
                             title=f"{name}, seed {episode.seed} ({outcome})")


def save_episode_strip(path: Path, episode: Episode, title: str, include: list[int] = ()) -> Path:
    """``viz.save_servo_strip`` of a recorded episode: frames spread over it plus ``include`` and its first
    relocalised one, each with the true target, the state's match and its score."""

    moved = [i for i, relocalised in enumerate(episode.relocalised) if relocalised]
    idx = pick_frames(len(episode.images), include=[*include, *moved[:1]])
    return save_servo_strip(path, [episode.images[i] for i in idx], idx, episode.template,
                            (WRIST_CAMERA_SIZE / 2, WRIST_CAMERA_SIZE / 2), [episode.true_px[i] for i in idx],
                            matched_px=[episode.matched_px[i] for i in idx], scores=[episode.scores[i] for i in idx],
                            relocalised=[episode.relocalised[i] for i in idx] if episode.relocalised else None,
                            title=title)


def replay_recorded(env, policy: Policy, episode: Episode) -> Episode:
    """``episode``'s seed run again on ``env`` by ``policy``, its images recorded (``run_episodes``' record):
    pictures of an episode that the evaluation did not record. Every controller but ``random`` (whose
    stream of actions goes on) replays it step for step on the same env (``replays``)."""
    return next(run_episodes(env, policy, [episode.seed], record=True))


def replays(evaluated: Episode, replay: Episode) -> bool:
    """Whether ``replay`` ended as ``evaluated`` did: same length, final error within 1e-3 px."""
    return replay.length == evaluated.length and abs(replay.final_px_error - evaluated.final_px_error) < 1e-3


def lost_steps(episode: Episode, threshold_px: float) -> list[int]:
    """Recorded steps whose state's match (``Episode.matched_px``) is missing or at least ``threshold_px``
    from the true target centre."""
    return [i for i, (matched, true) in enumerate(zip(episode.matched_px, episode.true_px))
            if not np.isfinite(matched).all() or np.hypot(*(np.asarray(matched) - true)) >= threshold_px]


def save_failure_pictures(out: Path, name: str, evaluated: Episode, replay: Episode, matcher=None) -> list[Path]:
    """Pictures of a failed episode, from its recorded ``replay`` (``replay_recorded``): ``failed_NAME_SEED.png``,
    a servo strip including the first step whose match was lost (``lost_steps``, 12.8 px) and the first
    relocalised one; and, where ``matcher`` (the state's) can ``explain`` its matches and the task has a goal
    image, ``explained_NAME_SEED.png``: why the matcher's own match went where it did at the first lost
    step and the last step (``viz.save_match_explanations``, the true target circled)."""

    threshold = UR5eVisualServoEnv.E_THRESH * WRIST_CAMERA_SIZE / 2
    lost = lost_steps(replay, threshold)
    moved = [i for i, relocalised in enumerate(replay.relocalised) if relocalised]
    title = f"{name}, seed {evaluated.seed}: failed, final error {evaluated.final_px_error:.1f} px"
    if not replays(evaluated, replay):
        title += f" (its re-run, drawn here, ended {replay.final_px_error:.1f} px off after {replay.length} steps)"
    paths = [save_episode_strip(out / f"failed_{name}_{evaluated.seed}.png", replay, title, include=lost[:1])]
    if matcher is None or not hasattr(matcher, "explain") or replay.goal_image is None:
        return paths
    goal = torch.from_numpy(replay.goal_image)[None]
    prepared = matcher.prepare_in_context(torch.from_numpy(replay.template)[None], goal_contexts(goal))
    rows = []
    for i in sorted({*lost[:1], len(replay.images) - 1}):
        off = np.hypot(*(np.asarray(replay.matched_px[i]) - replay.true_px[i]))
        state = (f"state's match {off:.0f} px off" if np.isfinite(off) else "no state match") + (
            ", reloc." if i in moved else "")
        rows.append(dict(goal_image=replay.goal_image, template_box=TEMPLATE_BOX, image=replay.images[i],
                         explanation=matcher.explain(torch.from_numpy(replay.images[i])[None], prepared,
                                                     target_px=tuple(replay.true_px[i])),
                         true_px=replay.true_px[i], label=f"step {i} ({state}):"))
    title = f"{name}, seed {evaluated.seed} (failed): the matcher's own match in cyan"
    paths.append(save_match_explanations(out / f"explained_{name}_{evaluated.seed}.png", rows, title=title))
    return paths


def controller_factory(name: str, checkpoint: Path | None = None, ibvs_gain: float = 10.0, trim: bool = False):
    """``env -> Policy`` for ``make_controller``, picklable, for Ray workers that build their own env."""
    return partial(_controller_on, name, checkpoint, ibvs_gain, trim)


def _controller_on(name: str, checkpoint: Path | None, ibvs_gain: float, trim: bool, env) -> Policy:
    return make_controller(name, env, checkpoint=checkpoint, ibvs_gain=ibvs_gain, trim=trim)


def evaluate_on_ray(make_env, make_policy, num_episodes: int, num_workers: int,
                    seed_offset: int = EVAL_SEED_OFFSET, desc: str | None = None,
                    record_first: bool = False) -> tuple[dict, list[Episode]]:
    """``evaluate`` with the episodes spread over ``num_workers`` Ray actors (``pipeline.distributed``;
    ``connect`` first). The same seeds give the same episodes as ``evaluate``, except for the
    ``random`` controller, whose stream of random actions is per worker."""

    seeds = [seed_offset + i for i in range(num_episodes)]
    episodes = list(tqdm(ray_episodes(seeds, make_env, make_policy, num_workers=num_workers,
                                      record_seeds=frozenset([seed_offset]) if record_first else frozenset()),
                         total=num_episodes, desc=desc, unit="episode", leave=False, disable=desc is None))
    return summarize(episodes), episodes


def markdown_table(rows: dict[str, dict]) -> str:
    """Rows of ``summarize`` dicts as a markdown table."""
    header = "| controller | episodes | success rate | median final error (px) | median steps to threshold | mean return |"
    lines = [header, "|---|---|---|---|---|---|"]
    for name, s in rows.items():
        steps = "-" if s["median_steps_to_threshold"] is None else f"{s['median_steps_to_threshold']:.0f}"
        lines.append(f"| {name} | {s['episodes']} | {s['success_rate']:.3f} | {s['median_final_px_error']:.2f} | "
                     f"{steps} | {s['mean_return']:.1f} |")
    return "\n".join(lines) + "\n"


def final_error_comparison(episodes: dict[str, list[Episode]], reference: str) -> dict[str, dict]:
    """Final pixel error of each controller beside ``reference``'s, episode by episode on the same
    held-out seeds: median and quartiles (px), and the share of episodes that ended closer to the
    goal than ``reference`` did (None for the reference itself)."""
    ref = {e.seed: e.final_px_error for e in episodes[reference]}
    out = {}
    for name, eps in episodes.items():
        errors = np.array([e.final_px_error for e in eps])
        paired = [(e.final_px_error, ref[e.seed]) for e in eps if e.seed in ref]
        q25, median, q75 = np.percentile(errors, [25, 50, 75]) if len(errors) else (float("nan"),) * 3
        out[name] = dict(median_px=float(median), q25_px=float(q25), q75_px=float(q75),
                         closer_than_reference=None if name == reference or not paired
                         else float(np.mean([a < b for a, b in paired])))
    return out


def final_error_table(comparison: dict[str, dict], reference: str) -> str:
    """``final_error_comparison`` as a markdown table, one column per controller."""
    names = list(comparison)
    lines = ["| final pixel error | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for key, label in (("median_px", "median (px)"), ("q25_px", "25th percentile (px)"),
                       ("q75_px", "75th percentile (px)")):
        lines.append(f"| {label} | " + " | ".join(f"{comparison[n][key]:.2f}" for n in names) + " |")
    closer = ["-" if comparison[n]["closer_than_reference"] is None else f"{comparison[n]['closer_than_reference']:.0%}"
              for n in names]
    lines.append(f"| episodes ending closer than {reference} | " + " | ".join(closer) + " |")
    return "\n".join(lines) + "\n"


PSI_BIN_DEG = 30.0


def by_psi(episodes: list[Episode], bin_deg: float = PSI_BIN_DEG) -> list[dict]:
    """Episodes of an uncalibrated variant binned by |psi| (``Episode.camera_mount``; bins of
    ``bin_deg`` from 0 to 180): per bin its range, the episode count, the success rate with a 95 %
    Wilson interval, the median final pixel error and the median steps to threshold (None if no
    episode of the bin reached it)."""
    if any(e.camera_mount is None for e in episodes):
        raise ValueError("by_psi needs episodes of an uncalibrated variant (Episode.camera_mount is None); "
                         "evaluate with variant 'uncalibrated' or 'hard'")
    psi = np.abs(np.array([e.camera_mount[0] for e in episodes]))
    edges = np.arange(0.0, 180.0 + bin_deg / 2, bin_deg)
    rows = []
    for low, high in zip(edges[:-1], edges[1:]):
        members = [e for e, p in zip(episodes, psi) if low <= p < high or (high >= 180.0 and p == 180.0)]
        summary = summarize(members)
        rows.append(dict(psi_low=float(low), psi_high=float(high), episodes=len(members),
                         success_rate=summary["success_rate"],
                         success_interval=wilson_interval(sum(e.success for e in members), len(members)),
                         median_final_px_error=summary["median_final_px_error"],
                         median_steps_to_threshold=summary["median_steps_to_threshold"]))
    return rows


def by_psi_table(rows_by_controller: dict[str, list[dict]]) -> str:
    """``by_psi`` rows of several controllers as one markdown table (a row per controller and bin)."""
    lines = ["| controller | abs(psi) (deg) | episodes | success (95 % CI) | median final error (px) | "
             "median steps to threshold |", "|---|---|---|---|---|---|"]
    for name, rows in rows_by_controller.items():
        for r in rows:
            if not r["episodes"]:
                lines.append(f"| {name} | {r['psi_low']:.0f}-{r['psi_high']:.0f} | 0 | - | - | - |")
                continue
            lo, hi = r["success_interval"]
            steps = "-" if r["median_steps_to_threshold"] is None else f"{r['median_steps_to_threshold']:.1f}"
            lines.append(f"| {name} | {r['psi_low']:.0f}-{r['psi_high']:.0f} | {r['episodes']} | "
                         f"{r['success_rate']:.2f} ({lo:.2f}-{hi:.2f}) | {r['median_final_px_error']:.2f} | {steps} |")
    return "\n".join(lines) + "\n"
