"""Train SAC on the matcher state s(t) = (e_x, e_y, gamma, a(t-1)) of UR5eVisualServo-v1.

    python scripts/collect_demos.py --episodes 50 --noise 0.3        # demos (noise: recoveries)
    python scripts/train_sac.py --bc-warmstart --demos datasets/ur5e_servo_demos
    python scripts/train_sac.py --out runs/scratch                    # SAC from scratch
    python scripts/train_sac.py --out runs/warm --resume              # continue after Ctrl-C

Writes to --out: checkpoint.pt (resume), agent.pt (evaluate.py --checkpoint), config.json,
train_episodes.csv, eval.csv, return_vs_episodes.png, alpha_loss_vs_episodes.png,
success_vs_episodes.png, final_eval.json. Last printed line: one JSON object.
"""

import argparse
import json
import os
import sys
from pathlib import Path

import _runtime_env  # noqa: F401,E402  (before torch)

import torch  # noqa: E402

from pipeline.rl.sac import REWARDS, SACConfig  # noqa: E402
from pipeline.rl.train import CHECKPOINT, TrainConfig, train  # noqa: E402


def parse_args(argv=None) -> TrainConfig:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bc-warmstart", action="store_true", help="pretrain actor and critic on --demos first")
    parser.add_argument("--demos", type=Path, default=Path("datasets/ur5e_servo_demos"), help="LeRobot dataset")
    parser.add_argument("--online-episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num-envs", type=int, default=1, help="only 1 is supported by the CPU training loop")
    parser.add_argument("--out", type=Path, default=None, help="run directory (default runs/<warm|scratch>_seed<S>)")
    parser.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt")
    parser.add_argument("--matcher", default="cnn_mobilenet_v2")
    parser.add_argument("--eval-every", type=int, default=20, help="online episodes between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=20, help="held-out episodes per periodic evaluation")
    parser.add_argument("--final-eval-episodes", type=int, default=100)
    parser.add_argument("--demo-fraction", type=float, default=0.5)
    parser.add_argument("--utd", type=int, default=SACConfig.utd_ratio, help="critic updates per env step")
    parser.add_argument("--bc-weight", type=float, default=SACConfig.bc_weight,
                        help="TD3+BC term on demo samples during fine-tuning (0: plain SAC actor loss)")
    parser.add_argument("--actor-warmup", type=int, default=SACConfig.actor_warmup_updates,
                        help="first online updates train the critics only")
    parser.add_argument("--reward", choices=REWARDS, default=SACConfig.reward,
                        help="paper: Eq. 4 as the env pays it; precision: plus a term linear in the error below the threshold")
    parser.add_argument("--precision-weight", type=float, default=SACConfig.precision_weight,
                        help="--reward precision: reward -weight * ||e|| / threshold inside the threshold")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (1: the small MLP updates slow down badly when oversubscribed)")
    args = parser.parse_args(argv)
    if args.num_envs != 1:
        parser.error("--num-envs > 1 is not supported by the training loop yet (collection supports it)")
    if args.online_episodes < 0:
        parser.error("--online-episodes must be >= 0")
    out = args.out or Path("runs") / f"{'warm' if args.bc_warmstart else 'scratch'}_seed{args.seed}"
    if (out / CHECKPOINT).exists() and not args.resume:
        parser.error(f"{out} already holds a run: pass --resume to continue it or choose another --out")
    if args.resume and not (out / CHECKPOINT).exists():
        parser.error(f"--resume: no {CHECKPOINT} in {out}")
    if args.bc_warmstart and not (args.demos / "meta" / "info.json").is_file():
        parser.error(f"--demos {args.demos} is not a LeRobot dataset; record one with scripts/collect_demos.py")
    torch.set_num_threads(args.threads)
    return TrainConfig(out=out, bc_warmstart=args.bc_warmstart, demos=args.demos if args.bc_warmstart else None,
                       online_episodes=args.online_episodes, seed=args.seed, matcher=args.matcher,
                       demo_fraction=args.demo_fraction, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                       final_eval_episodes=args.final_eval_episodes, sac=SACConfig(utd_ratio=args.utd, bc_weight=args.bc_weight,
                                                                actor_warmup_updates=args.actor_warmup,
                                                                reward=args.reward,
                                                                precision_weight=args.precision_weight))


def main(argv=None) -> dict:
    result = train(parse_args(argv))
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
