"""Behaviour cloning of the expert's demos with several history lengths k, on the same episodes.

    python scripts/collect_demos.py --variant uncalibrated --history 6 --noise 0.3 --episodes 50 --root D
    python scripts/bench/history_bc.py --demos D --histories 0 1 3 6 --episodes 50 --out reports/history_bc
    python scripts/bench/history_bc.py --demos D --histories 1 2 4 --mount-rotation-augment   # psi-augmented BC
    python scripts/bench/history_bc.py --demos D --histories 1 2 4 --holdout 0.2 --episodes 0  # offline fit only

The demos must have been recorded with a history >= max(k); for each k the policy state is the last
k + 1 per-step states of the recorded one (``demo_buffer(history=k)``), so every k sees the same
frames. Each k: BC of the clean expert labels (``SACAgent.pretrain_actor``, the warm start's BC), then
a deterministic evaluation on held-out seeds on an env with that history. Writes results.json (and,
on the uncalibrated variants, by_psi.json/.md/.png) and config.json to --out; prints one JSON line
per k, the last line being all of them.
"""

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import _paths  # noqa: F401,E402  (scripts/ on sys.path)
import _runtime_env  # noqa: E402  (before torch)

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from pipeline.evaluation import EVAL_SEED_OFFSET, agent_policy, by_psi, by_psi_table, evaluate  # noqa: E402
from pipeline.rl.demos import demo_buffer  # noqa: E402
from pipeline.rl.sac import SACAgent, SACConfig  # noqa: E402
from pipeline.rl.train import sac_config_for_env  # noqa: E402
from pipeline.servo_env import make_servo_env  # noqa: E402
from pipeline.viz import save_psi_plot  # noqa: E402
from tasks import Variant  # noqa: E402
from tasks.visual_servo import UNCALIBRATED_VARIANTS  # noqa: E402


@dataclass
class HistoryBCArgs:
    demos: Path
    """LeRobot dataset from collect_demos.py, recorded with --history >= max(--histories)."""
    histories: tuple[int, ...] = (0, 1, 3)
    """History lengths k to compare."""
    variant: Variant = "uncalibrated"
    """Task variant of the demos and the evaluation."""
    episodes: int = 50
    """Held-out evaluation episodes per k (seeds from EVAL_SEED_OFFSET; 0: no evaluation)."""
    bc_steps: int = 2000
    """BC steps (batch 256)."""
    seed: int = 0
    """Seed of the networks and the BC batches."""
    holdout: float = 0.0
    """Also fit BC on the first 1 - holdout of the demo transitions (whole episodes in recorded order,
    but the one cut) and report the MSE of tanh(mu) to the clean labels on the rest
    (``heldout_mse``, ``train_mse``): how well the state generalises, without an env. 0: off."""
    mount_rotation_augment: bool = False
    """Turn each BC batch's image errors by random angles (``SACConfig.mount_rotation_augment``)."""
    mount_features: bool = False
    """Give the actor the mount identified from the history (``SACConfig.mount_features``; k >= 1)."""
    out: Path = Path("reports/history_bc")
    """Output directory."""
    threads: int = 1
    """Torch CPU threads."""
    verbose: bool = False
    """Let third-party warnings and logs through."""


def heldout_fit(sac: SACConfig, demos, holdout: float) -> dict:
    """BC of a fresh agent on the first 1 - ``holdout`` of ``demos``; its MSE there and on the rest."""
    cut = int(len(demos) * (1 - holdout))
    train, heldout = demos.rows(slice(0, cut)), demos.rows(slice(cut, None))
    agent = SACAgent(sac)
    agent.pretrain_actor(train)

    def mse(buffer) -> float:
        with torch.no_grad():
            mean, _ = agent.actor(buffer.obs[:len(buffer)])
            return round(F.mse_loss(torch.tanh(mean), buffer.action[:len(buffer)]).item(), 4)
    return dict(train_mse=mse(train), heldout_mse=mse(heldout), heldout_transitions=len(heldout))


def main(argv=None) -> dict:
    args = _runtime_env.parse_cli(HistoryBCArgs, __file__, args=argv, description=__doc__)
    if not 0 <= args.holdout < 1 or args.episodes < 0:
        sys.exit(f"history_bc: --holdout must be in [0, 1) and --episodes >= 0, got {args.holdout}, {args.episodes}")
    if not (args.demos / "meta" / "info.json").is_file():
        sys.exit(f"history_bc: --demos {args.demos} is not a LeRobot dataset; record one with scripts/collect_demos.py")
    if args.mount_features and min(args.histories) < 1:
        sys.exit("history_bc: --mount-features reads the mount from a history: every --histories k must be >= 1")
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "config.json").write_text(json.dumps(asdict(args), default=str, indent=2))
    results, bins = {}, {}
    for k in args.histories:
        demos = demo_buffer(args.demos, actions="recorded", history=k)
        env = make_servo_env(variant=args.variant, history=k)
        try:
            sac = sac_config_for_env(SACConfig(), env, k, bc_steps=args.bc_steps, seed=args.seed,
                                     mount_rotation_augment=args.mount_rotation_augment,
                                     mount_features=args.mount_features)
            offline = heldout_fit(sac, demos, args.holdout) if args.holdout > 0 else {}
            agent = SACAgent(sac)
            bc_loss = agent.pretrain_actor(demos)
            if args.episodes > 0:
                summary, episodes = evaluate(env, agent_policy(agent), args.episodes, EVAL_SEED_OFFSET,
                                             desc=f"k={k}")
        finally:
            env.close()
        agent.save(args.out / f"agent_bc_k{k}.pt")
        results[f"k={k}"] = dict(history=k, demo_transitions=len(demos), bc_loss=bc_loss, **offline,
                                 **(summary if args.episodes > 0 else {}))
        if args.variant in UNCALIBRATED_VARIANTS and args.episodes > 0:
            bins[f"BC k={k}"] = by_psi(episodes)
        print(json.dumps(results[f"k={k}"]))
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    if bins:
        (args.out / "by_psi.json").write_text(json.dumps(bins, indent=2))
        (args.out / "by_psi.md").write_text(by_psi_table(bins))
        save_psi_plot(args.out / "by_psi.png", bins, title=f"BC of the expert, {args.variant}, {args.episodes} episodes")
    print(json.dumps(results))
    return results


if __name__ == "__main__":
    main()
