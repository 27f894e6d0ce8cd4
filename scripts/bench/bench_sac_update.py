"""Time one SAC update (batch 256, UTD 1, state-only input) for lerobot 0.6's SAC stack and ours.

    python scripts/bench/bench_sac_update.py --updates 100 --threads 1
"""

import time
from dataclasses import dataclass

import _paths  # noqa: F401,E402  (scripts/ on sys.path)
import _runtime_env  # (before torch)

import torch  # noqa: E402
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.gaussian_actor.configuration_gaussian_actor import GaussianActorConfig
from lerobot.policies.gaussian_actor.modeling_gaussian_actor import GaussianActorPolicy
from lerobot.rl.algorithms.sac.configuration_sac import SACAlgorithmConfig
from lerobot.rl.algorithms.sac.sac_algorithm import SACAlgorithm

from pipeline.rl.buffer import ReplayBuffer
from pipeline.rl.sac import SACAgent, SACConfig

OBS_DIM, ACTION_DIM, BATCH = 5, 2, 256


def lerobot_sac(matched: bool) -> SACAlgorithm:
    """lerobot's defaults (state encoder + two 256 layers), or ``matched`` to our depth (encoder + one)."""
    cfg = GaussianActorConfig(input_features={"observation.state": PolicyFeature(FeatureType.STATE, (OBS_DIM,))},
                              output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))})
    sac_cfg = SACAlgorithmConfig.from_policy_config(cfg)
    if matched:
        cfg.actor_network_kwargs.hidden_dims = sac_cfg.critic_network_kwargs.hidden_dims = [256]
    algorithm = SACAlgorithm(GaussianActorPolicy(cfg), sac_cfg)
    algorithm.make_optimizers_and_scheduler()
    return algorithm


def lerobot_batches(buffer: ReplayBuffer, generator: torch.Generator):
    while True:
        b = buffer.sample(BATCH, generator)
        yield {"state": {"observation.state": b.obs}, "action": b.action, "reward": b.reward,
               "next_state": {"observation.state": b.next_obs}, "done": b.terminated}


def seconds_per_update(update, n: int) -> float:
    update()  # warm-up
    start = time.perf_counter()
    for _ in range(n):
        update()
    return (time.perf_counter() - start) / n


@dataclass
class BenchArgs:
    updates: int = 100
    """Timed updates per agent."""
    threads: int = 1
    """Torch CPU threads."""


def main() -> None:
    args = _runtime_env.parse_cli(BenchArgs, __file__, description=__doc__)
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    n = 10_000
    buffer = ReplayBuffer.from_arrays(torch.rand(n, OBS_DIM, generator=g) * 2 - 1,
                                      torch.rand(n, ACTION_DIM, generator=g) * 2 - 1, -torch.ones(n),
                                      torch.rand(n, OBS_DIM, generator=g) * 2 - 1,
                                      (torch.rand(n, generator=g) < 0.05).float())
    ours = SACAgent(SACConfig(utd_ratio=1, batch_size=BATCH))
    agents = {"ours": (lambda: ours.update(buffer), [ours.actor, ours.critic])}
    for name, matched in (("lerobot default", False), ("lerobot matched", True)):
        theirs, batches = lerobot_sac(matched), lerobot_batches(buffer, g)
        agents[name] = (lambda t=theirs, b=batches: t.update(b), [theirs.policy, theirs.critic_ensemble])
    for name, (update, modules) in agents.items():
        params = sum(p.numel() for p in {id(p): p for m in modules for p in m.parameters() if p.requires_grad}.values())
        print(f"{name:16s} {params:7d} parameters  {1e3 * seconds_per_update(update, args.updates):5.1f} ms/update")

if __name__ == "__main__":
    main()
