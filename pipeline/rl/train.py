"""Online SAC training on the matcher state, with an optional BC warm start (train_sac.py); or,
with ``agent="pixels"``, of the end-to-end pixel agent (``pipeline.rl.drq``, from scratch only).

The loop, top to bottom (``train``):

1. the agent: new (``SACConfig``), or restored with its online buffer and counters from
   ``<out>/checkpoint.pt`` on ``resume``;
2. warm start (``bc_warmstart``, new runs only): BC actor pretraining on the expert's clean
   action labels, critic pretraining on the executed demo transitions; online batches then mix demo and online transitions
   (``WarmStartConfig.demo_fraction``, RLPD 50/50). From scratch: ``learning_starts`` random-action steps
   before the first update, and batches from the online buffer alone;
3. online episodes with stochastic actions; ``agent.update`` after every env step
   (``utd_ratio`` critic updates each); training episode i uses seed ``TRAIN_SEED_OFFSET + i``;
4. every ``eval_every`` online episodes (and before the first): deterministic evaluation on
   held-out seeds, a checkpoint, CSV logs and plots; at the end a final evaluation on
   ``final_eval_episodes`` held-out episodes, whose first ``eval_episodes`` also give the closing
   periodic row (the same seeds and policy, so they are not run twice): ``final_eval.json`` (with
   the failed seeds) and ``actions_final_eval.png`` (matcher-state agents;
   ``evaluation.save_action_picture``: the first failure's actions beside the IBVS law's), and that
   failure run again with its images:
   ``failed_final_eval_SEED.png`` and, for matchers that explain their matches,
   ``explained_final_eval_SEED.png`` (``evaluation.save_failure_pictures``).

Ctrl-C saves a checkpoint at the last finished episode; ``resume`` continues from there with the
same episode count and seeds. The checkpoint is replaced atomically (a SIGKILL leaves the previous
one) and holds the run's settings: a resume must use the same ones except ``RESUMABLE`` (stated,
and recorded in ``config.json`` under ``resumes``), otherwise ``ResumeMismatchError``; a checkpoint
that cannot be read raises ``CheckpointError``. Both are raised before anything is written.
"""

import csv
import json
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tqdm import tqdm

from pipeline.data.validate import require_intact
from pipeline.evaluation import (EVAL_SEED_OFFSET, TRAIN_SEED_OFFSET, agent_policy, evaluate, replay_recorded,
                                 save_action_picture, save_failure_pictures)
from pipeline.perception.config import MatcherPreset, matcher_config
from pipeline.servo_state import scale_settings, state_layout
from pipeline.rl.buffer import MixedSampler, ReplayBuffer
from pipeline.rl.demos import check_demo_settings, demo_buffer
from pipeline.rl.drq import PixelConfig, PixelSACAgent
from pipeline.rl.sac import SACAgent, SACConfig
from pipeline.rollout import Episode, Step, run_episodes, summarize
from pipeline.recipes import RECIPES, demos_root
from pipeline.servo_env import make_servo_env
from pipeline.viz import save_training_plots
from tasks import Variant
from tasks.visual_servo import variant_action_dim

CHECKPOINT = "checkpoint.pt"
EPISODE_LOG = "train_episodes.csv"
EVAL_LOG = "eval.csv"
RESUMABLE = ("online_episodes", "final_eval_episodes")
"""Settings a resumed run may change (they extend the run or size its final evaluation)."""
Agent = Literal["state", "pixels"]


def sac_config_for_env(sac: SACConfig, env, history: int, **overrides) -> SACConfig:
    """``sac`` with the sizes, state layout and success threshold of the servo ``env`` (a
    ``make_servo_env`` env stacking ``history`` past steps), then ``overrides``."""
    action_dim = env.unwrapped.single_action_space.shape[0]
    error_dims, previous_action_dims = state_layout(action_dim, history)
    return replace(sac, obs_dim=env.single_state_space.shape[0], action_dim=action_dim,
                   e_thresh=env.unwrapped.E_THRESH, error_dims=error_dims,
                   previous_action_dims=previous_action_dims, **overrides)


WARMSTART_FIELDS = {"bc_weight": "td3_bc_weight", "goal_rest_weight": "goal_rest_weight",
                    "prior_weight": "prior_weight", "previous_action_noise": "previous_action_noise"}
"""Each ``SACConfig`` field that the warm start sets, and the ``WarmStartConfig`` field that sets it."""


def warmstart_overrides(warmstart: "WarmStartConfig") -> dict:
    """The ``SACConfig`` fields that ``warmstart`` sets."""
    return {sac_field: getattr(warmstart, name) for sac_field, name in WARMSTART_FIELDS.items()}


def shadowed_sac_options(sac: SACConfig) -> list[str]:
    """The ``--sac.*`` options set away from their defaults that a warm start would overwrite, each
    named with the ``--warmstart.*`` option that sets it instead."""
    default = SACConfig()
    return [f"--sac.{field.replace('_', '-')} (set --warmstart.{name.replace('_', '-')} instead)"
            for field, name in WARMSTART_FIELDS.items() if getattr(sac, field) != getattr(default, field)]


class CheckpointError(RuntimeError):
    """``checkpoint.pt`` exists but cannot be read."""


class ResumeMismatchError(ValueError):
    """A resume asked for settings other than the run's."""


@dataclass
class WarmStartConfig:
    """What ``bc_warmstart`` adds to SAC (the pretraining step counts are ``SACConfig.bc_steps`` and
    ``SACConfig.critic_pretrain_steps``)."""

    td3_bc_weight: float = 2.5
    """Weight of the TD3+BC term (Fujimoto & Gu 2021) on the demo samples of each fine-tuning batch,
    with the Q term divided by mean|Q| (becomes ``SACConfig.bc_weight``; 0: plain SAC actor loss).
    Without it the BC actor was wrecked within one online episode (docs/design.md)."""
    demo_fraction: float = 0.5
    """Share of demo transitions in every fine-tuning batch (RLPD: 0.5)."""
    goal_rest_weight: float = 10.0
    """Weight of the goal-rest term of the fine-tuning actor loss (becomes
    ``SACConfig.goal_rest_weight``; 0: off): the actor must command no motion at the goal at rest.
    Eq. 4 pays nothing below the threshold, and without the term fine-tuning let the servo's final
    error grow 2-3x over BC's (docs/design.md, "Fine-tuning precision")."""
    prior_weight: float = RECIPES["default"].prior_weight
    """Weight of the prior term (becomes ``SACConfig.prior_weight``; 0: off; the realistic recipe's
    2.5): the actor's action on the online samples of each batch is pulled to the BC actor's, where
    the TD3+BC term does not reach and the critic's action gradient is noise."""
    previous_action_noise: float = RECIPES["default"].previous_action_noise
    """Std of the noise on a(t-1) in the actor's training states (becomes
    ``SACConfig.previous_action_noise``; 0: off; the realistic recipe's 0.5), so the clone follows the
    error rather than repeating its last action."""


@dataclass
class TrainConfig:
    """One training run. The defaults are the default variant's recipe; ``for_variant`` gives another
    variant's (``pipeline.recipes.RECIPES``)."""

    out: Path | None = None
    """Run directory: checkpoint.pt, agent.pt, agent_bc.pt, config.json, CSV logs, plots
    (None: runs/<variant>_<warm|scratch|pixels>_seed<seed>)."""
    agent: Agent = "state"
    """``state``: SAC on the matcher state s(t); ``pixels``: end-to-end pixel SAC (DrQ-style conv
    encoder on the wrist and goal images plus a(t-1); ``matcher`` is then unused; cheaper with
    ``--sac.utd-ratio 1``, see docs/design.md "Perception ablation")."""
    bc_warmstart: bool = False
    """Pretrain actor (BC) and critic on ``demos`` first, then mix demos into every batch (state agent only)."""
    demos: Path | None = Path(demos_root("default"))
    """LeRobot dataset from collect_demos.py (read with ``bc_warmstart`` only)."""
    online_episodes: int = RECIPES["default"].online_episodes
    """Online training episodes (training episode i uses seed TRAIN_SEED_OFFSET + i)."""
    seed: int = 0
    """Seed of the networks and of all sampling."""
    matcher: MatcherPreset = RECIPES["default"].matcher
    """Matcher preset producing the state s(t) (``perception.config.PRESETS``)."""
    variant: Variant = "default"
    """Task variant (``tasks.VARIANTS``)."""
    history: int = RECIPES["default"].history
    """Past per-step states stacked into the policy state (``ServoStateWrapper``); demos must have
    been recorded with at least as many (collect_demos.py --history)."""
    relocalise: int = RECIPES["default"].relocalise
    """Where the match registers weakly on the goal image, register the matcher's best K places too
    and take the best one (``ServoStateWrapper``; 3-axis variants, whose e_s comes from the goal
    registration; 0: off); demos must have been recorded with the same."""
    num_distractors: int = 4
    """Distractor objects per scene."""
    num_envs: int = 1
    """Parallel training envs (CPU: worker processes). With N > 1 each env step of every env is
    followed by one ``update``, as with one env; ``resume`` restarts the episodes that were
    running, so only N = 1 resumes to a log identical to an uninterrupted run."""
    learning_starts: int = 1000
    """From scratch only: random-action env steps before the first update."""
    eval_every: int = 20
    """Online episodes between held-out evaluations."""
    eval_episodes: int = 20
    """Held-out episodes per periodic evaluation."""
    final_eval_episodes: int = 100
    """Held-out episodes of the final evaluation."""
    buffer_capacity: int = 200_000
    """Online replay buffer size (transitions)."""
    max_episode_steps: int | None = None
    """Horizon override (None: the task's 200 steps); small values keep smoke tests fast."""
    warmstart: WarmStartConfig = field(default_factory=WarmStartConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    pixels: PixelConfig = field(default_factory=PixelConfig)
    """The pixel agent's images and encoder (with ``agent="pixels"``)."""

    def __post_init__(self):
        if self.out is None:
            kind = "warm" if self.bc_warmstart else "pixels" if self.agent == "pixels" else "scratch"
            self.out = Path("runs") / f"{self.variant}_{kind}_seed{self.seed}"

    @classmethod
    def for_variant(cls, variant: str, **overrides) -> "TrainConfig":
        """``variant``'s recipe (``RECIPES``), then ``overrides``."""
        recipe = RECIPES[variant]
        return cls(**{"variant": variant, "matcher": recipe.matcher, "history": recipe.history,
                      "relocalise": recipe.relocalise, "online_episodes": recipe.online_episodes,
                      "demos": Path(demos_root(variant)),
                      "warmstart": WarmStartConfig(prior_weight=recipe.prior_weight,
                                                   previous_action_noise=recipe.previous_action_noise),
                      "sac": SACConfig(mount_features=recipe.mount_features,
                                       mount_rotation_augment=recipe.mount_rotation_augment), **overrides})


def run_settings(cfg: TrainConfig) -> dict:
    """``cfg`` as a flat JSON-like dict (``sac.*`` and ``warmstart.*`` nested fields, paths absolute),
    without ``out``, the matcher as its full configuration (``MatcherConfig.to_record``) and, on 3-axis
    variants, the state's ``scale_source``, so that a run trained on another state is not resumed."""
    flat = json.loads(json.dumps(asdict(cfg), default=str))
    flat.pop("out")
    flat |= scale_settings(variant_action_dim(cfg.variant), cfg.relocalise)
    flat["matcher"] = matcher_config(cfg.matcher).to_record()
    if cfg.demos is not None:
        flat["demos"] = str(Path(cfg.demos).resolve())
    nested = ("sac", "warmstart")
    return {**{k: v for k, v in flat.items() if k not in nested},
            **{f"{group}.{k}": v for group in nested for k, v in flat[group].items()}}


def load_checkpoint(path: Path) -> dict:
    try:
        return torch.load(path, weights_only=False)
    except Exception as error:  # noqa: BLE001 - a truncated zip, a foreign pickle, ...
        raise CheckpointError(f"{path} cannot be read ({type(error).__name__}: {error}); it is truncated or not a "
                              "train_sac.py checkpoint. Nothing was written. Restore it from a copy, or start a new "
                              "run under another --out.") from error


def _resume_changes(cfg: TrainConfig, state: dict) -> dict:
    """Settings that differ from the checkpoint's run ({name: [run's, requested]}); raises
    ``ResumeMismatchError`` if any of them is not ``RESUMABLE``."""
    recorded = state.get("settings")
    if recorded is None:
        print(f"resume: {cfg.out / CHECKPOINT} predates recorded settings; they cannot be checked")
        return {}
    defaults = run_settings(TrainConfig())  # a setting newer than the checkpoint ran at its default
    changes = {k: [recorded.get(k, defaults.get(k)), v] for k, v in run_settings(cfg).items()
               if recorded.get(k, defaults.get(k)) != v}
    refused = {k: change for k, change in changes.items() if k not in RESUMABLE}
    if refused:
        raise ResumeMismatchError(
            f"cannot resume {cfg.out}: the run was trained with other settings:\n  "
            + "\n  ".join(f"{k}: run {old!r}, requested {new!r}" for k, (old, new) in refused.items())
            + "\nNothing was written. Resume with the run's settings, or start a new run under another --out.")
    return changes


def _save(cfg: TrainConfig, agent: SACAgent, online: ReplayBuffer, logs: dict, generator: torch.Generator):
    checkpoint = cfg.out / CHECKPOINT
    torch.save(dict(agent=agent.state_dict(), online=online.state_dict(), logs=logs, settings=run_settings(cfg),
                    generator=generator.get_state()), checkpoint.with_suffix(".tmp"))
    os.replace(checkpoint.with_suffix(".tmp"), checkpoint)  # a kill leaves the previous checkpoint whole
    agent.save(cfg.out / "agent.pt")
    for name, rows in ((EPISODE_LOG, logs["episodes"]), (EVAL_LOG, logs["evals"])):
        if rows:
            with open(cfg.out / name, "w", newline="") as f:
                # every column of any row (rows logged before a column existed leave it empty)
                writer = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for row in rows for k in row)), restval="")
                writer.writeheader()
                writer.writerows(rows)
    save_training_plots(cfg.out, logs["episodes"], logs["evals"], title=cfg.out.name)


def _eval_row(env, agent, online_episodes: int, episodes: int) -> dict:
    summary, _ = evaluate(env, agent_policy(agent), episodes, EVAL_SEED_OFFSET, desc=f"eval @ {online_episodes}")
    return dict(online_episodes=online_episodes, **summary)


def train(cfg: TrainConfig) -> dict:
    if cfg.agent == "pixels" and cfg.bc_warmstart:
        raise ValueError("the pixel agent has no warm start (the demos' images are video, not read into the buffer); "
                         "drop --bc-warmstart or use --agent state")
    shadowed = shadowed_sac_options(cfg.sac) if cfg.bc_warmstart else []
    if shadowed:
        raise ValueError("the warm start sets these SAC options itself: " + "; ".join(shadowed))
    checkpoint = cfg.out / CHECKPOINT
    state = load_checkpoint(checkpoint) if checkpoint.exists() else None
    changes = _resume_changes(cfg, state) if state is not None else {}  # a resume lists every changed setting
    if cfg.bc_warmstart:  # refuse demos of other settings, or damaged ones, before anything is built or written
        check_demo_settings(cfg.demos, variant=cfg.variant, history=cfg.history,
                            matcher=matcher_config(cfg.matcher).to_record(),
                            **scale_settings(variant_action_dim(cfg.variant), cfg.relocalise))
        require_intact(cfg.demos)
    cfg.out.mkdir(parents=True, exist_ok=True)
    horizon = {} if cfg.max_episode_steps is None else {"max_episode_steps": cfg.max_episode_steps}
    pixels = cfg.agent == "pixels"
    env_kwargs = dict(variant=cfg.variant, num_distractors=cfg.num_distractors, history=cfg.history,
                      image_size=cfg.pixels.image_size, observation="pixels" if pixels else "matcher",
                      relocalise=cfg.relocalise, **horizon)
    env = make_servo_env(cfg.matcher, num_envs=cfg.num_envs, **env_kwargs)
    eval_env = env if cfg.num_envs == 1 else make_servo_env(cfg.matcher, **env_kwargs)
    sac_cfg = sac_config_for_env(cfg.sac, env, cfg.history, seed=cfg.seed,
                                 **(warmstart_overrides(cfg.warmstart) if cfg.bc_warmstart else {}))
    if pixels:
        sac_cfg = replace(sac_cfg, obs_dim=sac_cfg.obs_dim + cfg.pixels.feature_dim)
    agent_class = PixelSACAgent if pixels else SACAgent
    if state is not None:
        agent = agent_class.from_state_dict(state["agent"])
        online = ReplayBuffer.from_state_dict(state["online"])
        logs = state["logs"]
        if changes:
            print(f"resume: changed {', '.join(f'{k} {old} -> {new}' for k, (old, new) in changes.items())}")
            logs.setdefault("resumes", []).append(dict(online_episodes=len(logs["episodes"]), changed=changes))
        generator = torch.Generator().manual_seed(cfg.seed)
        generator.set_state(state["generator"])
    else:
        agent = PixelSACAgent(sac_cfg, cfg.pixels) if pixels else SACAgent(sac_cfg)
        online = ReplayBuffer(cfg.buffer_capacity, env.single_state_space.shape[0], sac_cfg.action_dim,
                              image_shape=env.observation_space["pixels"].shape[-3:] if pixels else None)
        logs = dict(episodes=[], evals=[], env_steps=0, warmstart={})
        generator = torch.Generator().manual_seed(cfg.seed)
    sampler = online
    if cfg.bc_warmstart:
        # executed actions: consistent (s, a, s') for the critic; BC learns the clean expert labels
        demos = demo_buffer(cfg.demos, history=cfg.history, check=False)
        if not logs["warmstart"]:
            t0 = time.perf_counter()
            bc_loss = agent.pretrain_actor(demo_buffer(cfg.demos, actions="recorded", history=cfg.history, check=False))
            if sac_cfg.prior_weight > 0:
                agent.keep_prior()
            critic_loss = agent.pretrain_critic(demos)
            logs["warmstart"] = dict(demo_transitions=len(demos), bc_loss=bc_loss, critic_loss=critic_loss,
                                     seconds=round(time.perf_counter() - t0, 1))
            agent.save(cfg.out / "agent_bc.pt")  # the BC-only baseline
        sampler = MixedSampler(demos, online, cfg.warmstart.demo_fraction)
    (cfg.out / "config.json").write_text(json.dumps(dict(asdict(cfg), agent_config=asdict(agent.cfg),
                                                         matcher_config=matcher_config(cfg.matcher).to_record(),
                                                         resumes=logs.get("resumes", [])), default=str, indent=2))

    if not logs["evals"]:
        logs["evals"].append(_eval_row(eval_env, agent, 0, cfg.eval_episodes))
        _save(cfg, agent, online, logs, generator)
    start_episode = len(logs["episodes"])
    progress = tqdm(total=cfg.online_episodes, initial=start_episode, unit="episode", desc="online")
    collector = _OnlineCollector(agent, online, sampler, cfg, logs, generator, env.unwrapped.num_envs)
    seeds = [TRAIN_SEED_OFFSET + i for i in range(start_episode, cfg.online_episodes)]
    interrupted = False
    try:
        for episode in run_episodes(env, collector, seeds, on_step=collector.on_step):
            logs["episodes"].append(collector.log_row(episode))
            last, done = logs["episodes"][-1], len(logs["episodes"])
            progress.update(1)
            progress.set_postfix(ret=f"{last['return']:.0f}", success=last["success"],
                                 eval=f"{logs['evals'][-1]['success_rate']:.2f}")
            if done % cfg.eval_every == 0 and done < cfg.online_episodes:  # the last one: from the final evaluation
                logs["evals"].append(_eval_row(eval_env, agent, done, cfg.eval_episodes))
            _save(cfg, agent, online, logs, generator)
    except KeyboardInterrupt:
        interrupted = True
        print(f"\ninterrupted: checkpoint at {len(logs['episodes'])} online episodes; continue with --resume")
    progress.close()
    result = dict(online_episodes=len(logs["episodes"]), env_steps=logs["env_steps"], interrupted=interrupted,
                  warmstart=logs["warmstart"], out=str(cfg.out))
    if not interrupted:
        final, episodes = evaluate(eval_env, agent_policy(agent), cfg.final_eval_episodes, EVAL_SEED_OFFSET,
                                   desc="final eval")
        result |= {f"eval_{k}": v for k, v in final.items()}
        done = len(logs["episodes"])
        if logs["evals"][-1]["online_episodes"] != done:  # the closing periodic row: the same seeds, the same policy
            logs["evals"].append(dict(online_episodes=done, **summarize(episodes[:cfg.eval_episodes]))
                                 if cfg.final_eval_episodes >= cfg.eval_episodes
                                 else _eval_row(eval_env, agent, done, cfg.eval_episodes))
            _save(cfg, agent, online, logs, generator)
        result["eval_failed_seeds"] = [e.seed for e in episodes if not e.success]
        if episodes and episodes[0].actions:  # the matcher state's trace (the pixel env has no matcher)
            save_action_picture(cfg.out / "actions_final_eval.png", "final eval", episodes)
            failed = next((e for e in episodes if not e.success), None)
            if failed is not None:
                save_failure_pictures(cfg.out, "final_eval", failed,
                                      replay_recorded(eval_env, agent_policy(agent), failed),
                                      getattr(eval_env, "matcher", None))
        (cfg.out / "final_eval.json").write_text(json.dumps(result, indent=2))
    env.close()
    if eval_env is not env:
        eval_env.close()
    return result


class _OnlineCollector:
    """The exploration policy of the online episodes and the per-step learner (``on_step``): every
    env step adds its transition to the online buffer and, once learning has started, makes one
    ``agent.update``. From scratch, the first ``learning_starts`` steps take uniform random actions."""

    def __init__(self, agent: SACAgent, online: ReplayBuffer, sampler, cfg: TrainConfig, logs: dict,
                 generator: torch.Generator, num_envs: int):
        self.agent, self.online, self.sampler, self.cfg, self.logs = agent, online, sampler, cfg, logs
        self.generator, self.num_envs = generator, num_envs
        self.from_scratch = not cfg.bc_warmstart
        self.losses: dict[int, list[dict]] = {}
        self.started: dict[int, float] = {}
        self.update_seconds: dict[int, float] = {}

    def _learning(self) -> bool:
        return not self.from_scratch or self.logs["env_steps"] >= self.cfg.learning_starts

    def reset(self, env_indices: list[int], seeds: list[int]) -> None:
        for seed in seeds:
            self.losses[seed], self.started[seed], self.update_seconds[seed] = [], time.perf_counter(), 0.0

    def __call__(self, obs: dict) -> torch.Tensor:
        if not self._learning():
            return torch.rand(self.num_envs, self.agent.cfg.action_dim, generator=self.generator) * 2 - 1
        return torch.as_tensor(self.agent.act_on(obs), dtype=torch.float32)

    def on_step(self, step: Step) -> None:
        i = slice(step.env_index, step.env_index + 1)
        images = ({} if "pixels" not in step.obs
                  else dict(pixels=step.obs["pixels"][i], next_pixels=step.next_obs["pixels"][i]))
        self.online.add_batch(step.obs["state"][i], step.action[i], torch.tensor([step.reward]),
                              step.next_obs["state"][i], torch.tensor([float(step.terminated)]), **images)
        self.logs["env_steps"] += 1
        if self._learning():
            t0 = time.perf_counter()
            self.losses[step.episode.seed].append(self.agent.update(self.sampler))
            self.update_seconds[step.episode.seed] += time.perf_counter() - t0

    def log_row(self, episode: Episode) -> dict:
        losses = self.losses.pop(episode.seed)
        seconds = time.perf_counter() - self.started.pop(episode.seed)
        update_seconds = self.update_seconds.pop(episode.seed)

        def mean(key):
            values = [entry[key] for entry in losses if key in entry]
            return float(np.mean(values)) if values else None
        return dict(episode=episode.seed - TRAIN_SEED_OFFSET + 1, env_steps=self.logs["env_steps"],
                    **{"return": episode.episode_return}, length=episode.length, success=episode.success,
                    final_px_error=episode.final_px_error, alpha=self.agent.alpha, alpha_loss=mean("alpha_loss"),
                    critic_loss=mean("critic_loss"), actor_loss=mean("actor_loss"), seconds=round(seconds, 2),
                    updates=len(losses), update_seconds=round(update_seconds, 3))
