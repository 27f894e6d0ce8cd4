"""Online SAC training on the matcher state, with an optional BC warm start (train_sac.py).

The loop, top to bottom (``train``):

1. the agent: new (``SACConfig``), or restored with its online buffer and counters from
   ``<out>/checkpoint.pt`` on ``resume``;
2. warm start (``bc_warmstart``, new runs only): BC actor pretraining on the expert's clean
   action labels, critic pretraining on the executed demo transitions; online batches then mix demo and online transitions
   (``demo_fraction``, RLPD 50/50). From scratch: ``learning_starts`` random-action steps
   before the first update, and batches from the online buffer alone;
3. online episodes with stochastic actions; ``agent.update`` after every env step
   (``utd_ratio`` critic updates each); training episode i uses seed ``TRAIN_SEED_OFFSET + i``;
4. every ``eval_every`` online episodes (and before the first): deterministic evaluation on
   held-out seeds, a checkpoint, CSV logs and plots; at the end a final evaluation on
   ``final_eval_episodes`` held-out episodes.

Ctrl-C saves a checkpoint at the last finished episode; ``resume`` continues from there with the
same episode count and seeds.
"""

import csv
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from pipeline.evaluation import EVAL_SEED_OFFSET, TRAIN_SEED_OFFSET, agent_policy, evaluate, make_servo_env
from pipeline.rl.buffer import MixedSampler, ReplayBuffer
from pipeline.rl.sac import SACAgent, SACConfig
from pipeline.viz import save_training_plots

CHECKPOINT = "checkpoint.pt"
EPISODE_LOG = "train_episodes.csv"
EVAL_LOG = "eval.csv"


@dataclass
class TrainConfig:
    out: Path
    bc_warmstart: bool = False
    demos: Path | None = None
    online_episodes: int = 100
    seed: int = 0
    matcher: str = "cnn_mobilenet_v2"
    num_distractors: int = 4
    demo_fraction: float = 0.5
    learning_starts: int = 1000
    """From scratch only: random-action env steps before the first update."""
    eval_every: int = 20
    eval_episodes: int = 20
    final_eval_episodes: int = 100
    buffer_capacity: int = 200_000
    max_episode_steps: int | None = None
    """Horizon override (None: the task's 200 steps); small values keep smoke tests fast."""
    sac: SACConfig = field(default_factory=SACConfig)


def _save(cfg: TrainConfig, agent: SACAgent, online: ReplayBuffer, logs: dict, generator: torch.Generator):
    torch.save(dict(agent=agent.state_dict(), online=online.state_dict(), logs=logs,
                    generator=generator.get_state()), cfg.out / CHECKPOINT)
    agent.save(cfg.out / "agent.pt")
    for name, rows in ((EPISODE_LOG, logs["episodes"]), (EVAL_LOG, logs["evals"])):
        if rows:
            with open(cfg.out / name, "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=list(rows[0]))
                writer.writeheader()
                writer.writerows(rows)
    save_training_plots(cfg.out, logs["episodes"], logs["evals"], title=cfg.out.name)


def _eval_row(env, agent, online_episodes: int, episodes: int) -> dict:
    summary, _ = evaluate(env, agent_policy(agent), episodes, EVAL_SEED_OFFSET, desc=f"eval @ {online_episodes}")
    return dict(online_episodes=online_episodes, **summary)


def train(cfg: TrainConfig) -> dict:
    cfg.out.mkdir(parents=True, exist_ok=True)
    checkpoint = cfg.out / CHECKPOINT
    horizon = {} if cfg.max_episode_steps is None else {"max_episode_steps": cfg.max_episode_steps}
    env = make_servo_env(cfg.matcher, cfg.num_distractors, **horizon)
    sac_cfg = SACConfig(**{**asdict(cfg.sac), "seed": cfg.seed, "e_thresh": env.unwrapped.E_THRESH,
                           "action_dim": env.unwrapped.single_action_space.shape[0]})
    sac_cfg.obs_dim = 3 + sac_cfg.action_dim
    if checkpoint.exists():
        state = torch.load(checkpoint, weights_only=False)
        agent = SACAgent.from_state_dict(state["agent"])
        online = ReplayBuffer.from_state_dict(state["online"])
        logs = state["logs"]
        generator = torch.Generator().manual_seed(cfg.seed)
        generator.set_state(state["generator"])
    else:
        agent = SACAgent(sac_cfg)
        online = ReplayBuffer(cfg.buffer_capacity, sac_cfg.obs_dim, sac_cfg.action_dim)
        logs = dict(episodes=[], evals=[], env_steps=0, warmstart={})
        generator = torch.Generator().manual_seed(cfg.seed)
    sampler = online
    if cfg.bc_warmstart:
        from pipeline.rl.demos import demo_buffer  # imports lerobot: only when needed
        demos = demo_buffer(cfg.demos)  # executed actions: consistent (s, a, s') for the critic
        if not logs["warmstart"]:
            t0 = time.perf_counter()
            bc_loss = agent.pretrain_actor(demo_buffer(cfg.demos, actions="recorded"))  # clean expert labels
            critic_loss = agent.pretrain_critic(demos)
            logs["warmstart"] = dict(demo_transitions=len(demos), bc_loss=bc_loss, critic_loss=critic_loss,
                                     seconds=round(time.perf_counter() - t0, 1))
            agent.save(cfg.out / "agent_bc.pt")  # the BC-only baseline
        sampler = MixedSampler(demos, online, cfg.demo_fraction)
    (cfg.out / "config.json").write_text(json.dumps(asdict(cfg), default=str, indent=2))

    if not logs["evals"]:
        logs["evals"].append(_eval_row(env, agent, 0, cfg.eval_episodes))
        _save(cfg, agent, online, logs, generator)
    start_episode = len(logs["episodes"])
    progress = tqdm(total=cfg.online_episodes, initial=start_episode, unit="episode", desc="online")
    interrupted = False
    try:
        for episode in range(start_episode, cfg.online_episodes):
            logs["episodes"].append(_train_episode(env, agent, online, sampler, cfg, logs, generator, episode))
            last = logs["episodes"][-1]
            progress.update(1)
            progress.set_postfix(ret=f"{last['return']:.0f}", success=last["success"],
                                 eval=f"{logs['evals'][-1]['success_rate']:.2f}")
            if (episode + 1) % cfg.eval_every == 0 or episode + 1 == cfg.online_episodes:
                logs["evals"].append(_eval_row(env, agent, episode + 1, cfg.eval_episodes))
            _save(cfg, agent, online, logs, generator)
    except KeyboardInterrupt:
        interrupted = True
        print(f"\ninterrupted: checkpoint at {len(logs['episodes'])} online episodes; continue with --resume")
    progress.close()
    result = dict(online_episodes=len(logs["episodes"]), env_steps=logs["env_steps"], interrupted=interrupted,
                  warmstart=logs["warmstart"], out=str(cfg.out))
    if not interrupted:
        final, _ = evaluate(env, agent_policy(agent), cfg.final_eval_episodes, EVAL_SEED_OFFSET, desc="final eval")
        result |= {f"eval_{k}": v for k, v in final.items()}
        (cfg.out / "final_eval.json").write_text(json.dumps(result, indent=2))
    env.close()
    return result


def _train_episode(env, agent: SACAgent, online: ReplayBuffer, sampler, cfg: TrainConfig, logs: dict,
                   generator: torch.Generator, episode: int) -> dict:
    """One online episode with updates after every step; returns its log row."""
    obs, _ = env.reset(seed=TRAIN_SEED_OFFSET + episode)
    state = obs["state"]
    total, length, losses, t0 = 0.0, 0, [], time.perf_counter()
    from_scratch = not cfg.bc_warmstart
    while True:
        if from_scratch and logs["env_steps"] < cfg.learning_starts:
            action = torch.rand(1, agent.cfg.action_dim, generator=generator) * 2 - 1
        else:
            action = torch.as_tensor(agent.act(state), dtype=torch.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        online.add_batch(state, action, reward, obs["state"], terminated.float())
        logs["env_steps"] += 1
        total += float(reward[0])
        length += 1
        if not from_scratch or logs["env_steps"] >= cfg.learning_starts:
            losses.append(agent.update(sampler))
        state = obs["state"]
        if bool(terminated[0]) or bool(truncated[0]):
            break
    mean = lambda key: float(np.mean([l[key] for l in losses if key in l])) if any(key in l for l in losses) else None
    return dict(episode=episode + 1, env_steps=logs["env_steps"], **{"return": total}, length=length,
                success=bool(info["success"][0]), final_px_error=float(info["px_error"][0]),
                alpha=agent.alpha, alpha_loss=mean("alpha_loss"), critic_loss=mean("critic_loss"),
                actor_loss=mean("actor_loss"), seconds=round(time.perf_counter() - t0, 2))
