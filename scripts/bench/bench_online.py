"""Paired benchmark of the online loop's parts, the code of a git revision (``--rev``) against the
working tree's, interleaved in one process so that the machine's load hits both alike:

- ``update``: ms per ``SACAgent.update`` (the env step's learner work: UTD critic updates and one
  actor/temperature update, the default warm start's loss terms) and per critic pre-training step,
  on demo + online buffers mixed 50/50; the baseline agent is the revision's ``pipeline/rl/sac.py``
  loaded as a temporary module. ``floor``: the same networks, batch and UTD in a bare loop (plain SAC
  losses on pre-drawn batches, stacked twin critics, fused Adam): what no bookkeeping costs.
- ``reset``: ms per reset of the default task (a new scene every episode), the baseline with
  ManiSkill's own scene teardown (a forced full ``gc.collect()``), the new with the task's.
- ``online``: env steps/s of online training episodes (matcher state, the agent's action and one
  ``update`` per step; the env driven by the IBVS law so that episodes end as a warm-started agent's
  do), old and new episodes alternating on the same seeds.

    python scripts/bench/bench_online.py [--rev 8187c51] [--parts update reset online]

The last printed line is one JSON object: per part old, new and old/new (the speed-up).
"""

import gc
import importlib.util
import json
import subprocess
import sys
import time
import types
from dataclasses import dataclass, replace
from pathlib import Path

import _paths  # noqa: F401,E402  (scripts/ on sys.path)
import _runtime_env  # (before torch)

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from mani_skill.envs.sapien_env import BaseEnv  # noqa: E402

from pipeline.rl import sac as new_sac  # noqa: E402
from pipeline.rl.buffer import MixedSampler, ReplayBuffer  # noqa: E402
from pipeline.rl.train import TrainConfig, sac_config_for_env, warmstart_overrides  # noqa: E402
from pipeline.rollout import proportional_policy, run_episodes  # noqa: E402
from pipeline.servo_env import make_servo_env  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
BASELINE = "8187c51"
"""The commit before the batched critics and the cheaper teardown."""


def module_at(rev: str, path: str, name: str) -> types.ModuleType:
    """The file ``path`` as it was at git revision ``rev``, imported as module ``name``."""
    source = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=REPO, check=True, capture_output=True,
                            text=True).stdout
    module = importlib.util.module_from_spec(importlib.util.spec_from_loader(name, loader=None))
    exec(compile(source, f"{rev}:{path}", "exec"), module.__dict__)
    sys.modules[name] = module
    return module


def paired_ms(calls: dict, rounds: int, per_round: int = 1) -> dict:
    """Median ms per call of each of ``calls`` ({name: fn}), called in turn ``rounds`` times."""
    samples = {name: [] for name in calls}
    for _ in range(rounds):
        for name, fn in calls.items():
            t0 = time.perf_counter()
            for _ in range(per_round):
                fn()
            samples[name].append((time.perf_counter() - t0) / per_round)
    return {name: round(1e3 * float(np.median(s)), 3) for name, s in samples.items()}


def random_buffer(n: int, obs_dim: int, action_dim: int, seed: int, is_demo: bool) -> ReplayBuffer:
    g = torch.Generator().manual_seed(seed)
    return ReplayBuffer.from_arrays(torch.rand(n, obs_dim, generator=g) * 2 - 1,
                                    torch.rand(n, action_dim, generator=g) * 2 - 1, -torch.ones(n),
                                    torch.rand(n, obs_dim, generator=g) * 2 - 1,
                                    (torch.rand(n, generator=g) < 0.05).float(), is_demo=is_demo)


def recipe_config(env) -> new_sac.SACConfig:
    """The default variant's warm-started SAC configuration, sized for ``env``."""
    cfg = TrainConfig()
    return sac_config_for_env(cfg.sac, env, cfg.history, actor_warmup_updates=0, **warmstart_overrides(cfg.warmstart))


class BareLoop:
    """Plain SAC (no BC, prior or goal-rest terms) with the agent's network sizes, batch and UTD on
    batches drawn beforehand: stacked twin critics, fused Adam, one foreach Polyak step."""

    def __init__(self, cfg: new_sac.SACConfig, sampler):
        agent = new_sac.SACAgent(cfg)
        self.actor, self.critic, self.target = agent.actor, agent.critic, agent.critic_target
        self.actor_opt, self.critic_opt = agent.actor_opt, agent.critic_opt
        self.log_alpha, self.cfg = agent.log_alpha, cfg
        self.pairs = (list(self.target.parameters()), list(self.critic.parameters()))
        g = torch.Generator().manual_seed(1)
        self.batches = [sampler.sample(cfg.batch_size, g) for _ in range(cfg.utd_ratio)]
        self.noise = torch.randn(cfg.utd_ratio + 1, cfg.batch_size, cfg.action_dim, generator=g)

    def squashed(self, obs, noise):
        mean, log_std = self.actor(obs)
        u = mean + log_std.exp() * noise
        return torch.tanh(u), (-0.5 * noise.square() - log_std - 2 * (np.log(2) - u - F.softplus(-2 * u))).sum(-1)

    def update(self):
        alpha = self.log_alpha.detach().exp()
        for batch, noise in zip(self.batches, self.noise):
            with torch.no_grad():
                next_action, next_log_prob = self.squashed(batch.next_obs, noise)
                target = batch.reward + self.cfg.gamma * (1 - batch.terminated) * (
                    self.target(batch.next_obs, next_action).amin(0) - alpha * next_log_prob)
            q = self.critic(batch.obs, batch.action)
            self.critic_opt.zero_grad()
            F.mse_loss(q, target.expand_as(q)).backward()
            self.critic_opt.step()
            with torch.no_grad():
                torch._foreach_lerp_(*self.pairs, self.cfg.tau)
        action, log_prob = self.squashed(batch.obs, self.noise[-1])
        self.actor_opt.zero_grad()
        (alpha * log_prob - self.critic(batch.obs, action).amin(0)).mean().backward()
        self.actor_opt.step()


def bench_update(old_sac, env, args) -> dict:
    cfg = recipe_config(env)
    demo = random_buffer(3000, cfg.obs_dim, cfg.action_dim, 0, is_demo=True)
    online = random_buffer(20_000, cfg.obs_dim, cfg.action_dim, 1, is_demo=False)
    sampler = MixedSampler(demo, online)
    old, new = old_sac.SACAgent(old_sac.SACConfig(**vars(cfg))), new_sac.SACAgent(cfg)
    for agent in (old, new):
        agent.keep_prior()
    floor = BareLoop(cfg, sampler)
    plain = replace(cfg, bc_weight=0.0, goal_rest_weight=0.0, prior_weight=0.0)
    old_plain, new_plain = old_sac.SACAgent(old_sac.SACConfig(**vars(plain))), new_sac.SACAgent(plain)
    calls = dict(old=lambda: old.update(sampler), new=lambda: new.update(sampler),
                 old_plain=lambda: old_plain.update(sampler), new_plain=lambda: new_plain.update(sampler),
                 floor=floor.update,
                 old_critic_pretrain=lambda: old._critic_update(old.sample(demo)),
                 new_critic_pretrain=lambda: new._critic_update(new.sample(demo)))
    paired_ms(calls, 5)  # warm-up
    ms = paired_ms(calls, args.update_rounds, per_round=5)
    return dict(ms=ms, utd_ratio=cfg.utd_ratio, batch_size=cfg.batch_size,
                speedup=round(ms["old"] / ms["new"], 2), speedup_plain=round(ms["old_plain"] / ms["new_plain"], 2),
                speedup_critic_pretrain=round(ms["old_critic_pretrain"] / ms["new_critic_pretrain"], 2),
                new_plain_over_floor=round(ms["new_plain"] / ms["floor"], 2),
                old_plain_over_floor=round(ms["old_plain"] / ms["floor"], 2))


def with_stock_teardown(env):
    """``env`` whose task tears its scene down as ManiSkill's ``BaseEnv._clear`` does (the baseline)."""
    task = env.unwrapped
    task._clear = types.MethodType(BaseEnv._clear, task)
    return env


def timed_teardown(env, seconds: list[float]):
    """``env`` whose task appends the seconds of each scene teardown (``_clear``) to ``seconds``."""
    task = env.unwrapped
    clear = task._clear

    def timed():
        t0 = time.perf_counter()
        clear()
        seconds.append(time.perf_counter() - t0)
    task._clear = timed
    return env


def bench_reset(args) -> dict:
    teardown = dict(old=[], new=[])
    envs = dict(old=timed_teardown(with_stock_teardown(make_servo_env("paper")), teardown["old"]),
                new=timed_teardown(make_servo_env("paper"), teardown["new"]))
    seeds = iter(range(10_000, 10_000 + 2 * args.resets + 4))
    calls = {name: (lambda e=env: e.reset(seed=next(seeds))) for name, env in envs.items()}
    paired_ms(calls, 2)
    for samples in teardown.values():
        samples.clear()
    ms = paired_ms(calls, args.resets)
    teardown_ms = {name: round(1e3 * float(np.median(s)), 2) for name, s in teardown.items()}
    for env in envs.values():
        env.close()
    return dict(reset_ms=ms, teardown_ms=teardown_ms, speedup=round(ms["old"] / ms["new"], 2))


class Learner:
    """The training loop's per-step work: the agent's stochastic action (computed for its cost; the env
    is driven by the IBVS law on the matcher state, so episodes end as a warm-started agent's do, and
    alike for old and new), the transition into the online buffer, one ``update``."""

    def __init__(self, agent, sampler, online: ReplayBuffer):
        self.agent, self.sampler, self.online = agent, sampler, online
        self.servo = proportional_policy(error_key="matcher")

    def __call__(self, obs: dict) -> torch.Tensor:
        self.agent.act_on(obs)
        return self.servo(obs)

    def on_step(self, step) -> None:
        self.online.add_batch(step.obs["state"], step.action, torch.tensor([step.reward]), step.next_obs["state"],
                              torch.tensor([float(step.terminated)]))
        self.agent.update(self.sampler)


def bench_online(old_sac, args) -> dict:
    horizon = dict(max_episode_steps=args.max_episode_steps)
    envs = dict(old=with_stock_teardown(make_servo_env("paper", **horizon)), new=make_servo_env("paper", **horizon))
    cfg = recipe_config(envs["new"])
    demo = random_buffer(3000, cfg.obs_dim, cfg.action_dim, 0, is_demo=True)
    learners = {}
    for name, module in (("old", old_sac), ("new", new_sac)):
        agent = module.SACAgent(module.SACConfig(**vars(cfg)))
        agent.keep_prior()
        online = ReplayBuffer(100_000, cfg.obs_dim, cfg.action_dim)
        learners[name] = Learner(agent, MixedSampler(demo, online), online)
    steps, seconds = dict(old=0, new=0), dict(old=0.0, new=0.0)
    for seed in range(args.episodes):
        for name in ("old", "new"):
            t0 = time.perf_counter()
            episode = next(run_episodes(envs[name], learners[name], [20_000 + seed], on_step=learners[name].on_step))
            seconds[name] += time.perf_counter() - t0
            steps[name] += episode.length
    for env in envs.values():
        env.close()
    rate = {name: round(steps[name] / seconds[name], 2) for name in steps}
    return dict(env_steps_per_s=rate, env_steps=steps, episodes=args.episodes, max_episode_steps=args.max_episode_steps,
                speedup=round(rate["new"] / rate["old"], 2))


@dataclass
class BenchArgs:
    rev: str = BASELINE
    """Git revision whose ``pipeline/rl/sac.py`` is the baseline learner."""
    parts: tuple[str, ...] = ("update", "reset", "online")
    """Which parts to run (update, reset, online), in this order."""
    update_rounds: int = 40
    """Interleaved rounds of 5 updates per learner."""
    resets: int = 20
    """Resets per env."""
    episodes: int = 4
    """Online episodes per side."""
    max_episode_steps: int = 200
    """Horizon of the online episodes (the task's: 200)."""
    threads: int = 1
    """Torch CPU threads (train_sac.py's default: 1)."""


def main(argv=None):
    args = _runtime_env.parse_cli(BenchArgs, __file__, args=argv, description=__doc__)
    torch.set_num_threads(args.threads)
    old_sac = module_at(args.rev, "pipeline/rl/sac.py", "baseline_sac")
    results = dict(rev=args.rev, threads=args.threads)
    for part in args.parts:
        if part == "update":
            env = make_servo_env("paper")
            results[part] = bench_update(old_sac, env, args)
            env.close()
        elif part == "reset":
            results[part] = bench_reset(args)
        elif part == "online":
            results[part] = bench_online(old_sac, args)
        else:
            raise SystemExit(f"unknown part {part!r}; choose from update, reset, online")
        print(part, json.dumps(results[part]), flush=True)
        gc.collect()
    print(json.dumps(results))


if __name__ == "__main__":
    main()
