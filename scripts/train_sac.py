"""Train SAC on the matcher state s(t) = (e_x, e_y, gamma, a(t-1)) of UR5eVisualServo-v1, or
(``--agent pixels``) the end-to-end pixel agent on the wrist and goal images plus a(t-1).

    python scripts/collect_demos.py                                   # demos, the default recipe
    python scripts/train_sac.py --bc-warmstart                        # datasets/default_demos -> runs/default_warm_seed0
    python scripts/train_sac.py --bc-warmstart --variant realistic    # that variant's recipe, datasets/realistic_demos
    python scripts/train_sac.py                                       # SAC from scratch -> runs/default_scratch_seed0
    python scripts/train_sac.py --bc-warmstart --resume               # continue runs/default_warm_seed0 after a kill
    python scripts/train_sac.py --agent pixels --sac.utd-ratio 1 --sac.batch-size 128   # pixel SAC

``--variant X`` applies that variant's recipe (``pipeline/recipes.py``: matcher, history,
relocalisation, online episodes, warm-start terms, mount features); every field stays overridable
(``--help`` shows the resolved values) and ``config.json`` records them.

Writes to --out: checkpoint.pt (resume), agent.pt and agent_bc.pt (evaluate.py --checkpoint),
config.json, train_episodes.csv, eval.csv, return_vs_episodes.png, alpha_loss_vs_episodes.png,
success_vs_episodes.png, final_eval.json (with the failed held-out seeds), actions_final_eval.png (the
first failed final-evaluation episode: its actions beside the IBVS law's) and that episode run again with
its images, failed_final_eval_SEED.png and (deep matchers) explained_final_eval_SEED.png. Last printed
line: one JSON object.

``--resume`` must repeat the run's flags: other settings are refused (only --online-episodes and
--final-eval-episodes may change; the change is printed and recorded in config.json), as is a
damaged checkpoint, before anything is written.
"""

import json
import sys
from dataclasses import dataclass, fields

import _runtime_env  # noqa: E402  (before torch)

import torch  # noqa: E402

from pipeline.data import DatasetNotIntactError  # noqa: E402
from pipeline.perception import check_weights  # noqa: E402
from pipeline.perception.config import matcher_config  # noqa: E402
from pipeline.perception.weights import MissingWeightsError  # noqa: E402
from pipeline.recipes import variant_in  # noqa: E402
from pipeline.rl.demos import DemoSettingsError, recorded_settings  # noqa: E402
from pipeline.rl.train import (CHECKPOINT, CheckpointError, ResumeMismatchError, TrainConfig,  # noqa: E402
                                shadowed_sac_options, train)
from pipeline.servo_state import DEFAULT_SCALE_SOURCE, relocalise_problem, scale_matcher_problem  # noqa: E402
from tasks.visual_servo import UNCALIBRATED_VARIANTS, variant_action_dim  # noqa: E402


@dataclass
class TrainArgs(TrainConfig):
    """The training config plus what only the command line needs."""

    resume: bool = False
    """Continue the run in --out from its checkpoint.pt."""
    threads: int = 1
    """Torch CPU threads (1: the small MLP updates slow down badly when oversubscribed)."""
    verbose: bool = False
    """Let third-party warnings and logs through."""


def parse_args(argv=None) -> TrainConfig:
    argv = sys.argv[1:] if argv is None else argv
    default = TrainArgs.for_variant(variant_in(argv))
    default.out = None  # resolved from the parsed --seed, --bc-warmstart and --agent
    args = _runtime_env.parse_cli(TrainArgs, __file__, args=argv, default=default, description=__doc__)
    out = args.out
    shadowed = shadowed_sac_options(args.sac) if args.bc_warmstart else []
    relocalise = relocalise_problem(variant_action_dim(args.variant), DEFAULT_SCALE_SOURCE, args.relocalise)
    config = matcher_config(args.matcher)
    matcher = scale_matcher_problem(variant_action_dim(args.variant), config.name, config.estimates_scale)
    uncalibrated = args.variant in UNCALIBRATED_VARIANTS
    problems = [message for failed, message in (
        (args.online_episodes < 0, "--online-episodes must be >= 0"),
        (args.num_envs < 1, "--num-envs must be >= 1"),
        ((out / CHECKPOINT).exists() and not args.resume,
         f"{out} already holds a run: pass --resume to continue it or choose another --out"),
        (args.resume and not (out / CHECKPOINT).exists(), f"--resume: no {CHECKPOINT} in {out}"),
        (args.bc_warmstart and args.agent == "pixels", "--agent pixels has no warm start: drop --bc-warmstart"),
        (bool(shadowed), "--bc-warmstart sets these SAC options itself: " + "; ".join(shadowed)),
        (args.sac.mount_features and args.history < 1,
         "--sac.mount-features reads the camera mount from a history: pass --history 1 or more (4 is measured)"),
        (args.agent == "pixels" and (args.sac.mount_features or args.sac.mount_rotation_augment),
         "--agent pixels has no matcher state: drop --sac.mount-features / --sac.mount-rotation-augment"),
        (relocalise is not None, f"--variant {args.variant} --relocalise {args.relocalise}: {relocalise}"),
        (matcher is not None, f"--variant {args.variant} --matcher {args.matcher}: {matcher}"),
        (uncalibrated and args.agent == "state" and args.history < 1,
         f"--variant {args.variant} hides the camera mount, which the policy identifies from a history: without "
         "one BC succeeded in 1 of 20 held-out episodes; keep the recipe's --history 4 (>= 1)"),
        (args.bc_warmstart and (args.demos is None or not (args.demos / "meta" / "info.json").is_file()),
         f"--demos {args.demos} is not a LeRobot dataset; record one with: python scripts/collect_demos.py "
         f"--variant {args.variant} --root {args.demos}"),
    ) if failed]
    if problems:
        sys.exit("train_sac: " + "; ".join(problems))
    try:
        if args.agent == "state":  # the pixel agent runs no matcher
            check_weights(args.matcher)
    except MissingWeightsError as error:
        sys.exit(f"train_sac: {error}")
    recorded = recorded_settings(args.demos) if args.bc_warmstart else None
    if recorded is not None and args.variant == "default" and recorded.get("noise") == 0:
        print(f"train_sac: warning: {args.demos} holds clean demos (--noise 0): fine-tuning from 100 of them ended at "
              "1.29 px median final error against BC's 0.57 (50 held-out episodes); the recipe records with DART "
              "noise 0.3 (0.31-0.43 px over 3 seeds)", file=sys.stderr)
    if uncalibrated and args.agent == "state" and not args.sac.mount_features:
        print(f"train_sac: warning: --variant {args.variant} without --sac.mount-features: the recipe reads the "
              "mount from the history in closed form (docs/design.md, \"Uncalibrated variant\")", file=sys.stderr)
    torch.set_num_threads(args.threads)
    config = {f.name: getattr(args, f.name) for f in fields(TrainConfig)}
    return TrainConfig(**{**config, "demos": args.demos if args.bc_warmstart else None})


def main(argv=None) -> dict:
    try:
        result = train(parse_args(argv))
    except (CheckpointError, ResumeMismatchError, DemoSettingsError, DatasetNotIntactError) as error:
        sys.exit(f"train_sac: {_runtime_env.one_line(error)}")
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
