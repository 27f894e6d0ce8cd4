"""Evaluate controllers on held-out seeds of UR5eVisualServo-v1 (matcher state, CPU).

    python scripts/evaluate.py --checkpoint runs/warm_seed0/agent.pt                 # + expert, ibvs, random
    python scripts/evaluate.py --checkpoint bc=runs/warm_seed0/agent_bc.pt warm=runs/warm_seed0/agent.pt
    python scripts/evaluate.py --controllers expert ibvs --episodes 50 --out reports/eval

For each controller: success rate, median final pixel error, median steps to threshold, mean
return; then the final pixel errors side by side (median, quartiles, and the share of episodes
that ended closer to the goal than --reference did on the same seed; default reference: the first
checkpoint, e.g. BC beside BC + SAC). Writes results.json, final_error.json, results.md (both
tables) and a servoing strip per controller (first episode, the matcher's peak marked) to --out;
prints one JSON line per controller, one with the final-error comparison, the last line being all
summaries together.
"""

import argparse
import json
from pathlib import Path

import _runtime_env  # noqa: F401,E402  (before torch)

import torch  # noqa: E402

from pipeline.evaluation import (CONTROLLERS, EVAL_SEED_OFFSET, evaluate, final_error_comparison,  # noqa: E402
                                 final_error_table, make_controller, make_servo_env, markdown_table)
from pipeline.viz import pick_frames, save_servo_strip  # noqa: E402


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", nargs="+", default=[], metavar="[LABEL=]PATH",
                        help="agents from train_sac.py (agent.pt, agent_bc.pt); LABEL defaults to the run directory")
    parser.add_argument("--controllers", nargs="+", choices=CONTROLLERS, default=None,
                        help="default: checkpoint (if given), expert, ibvs, random")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed-offset", type=int, default=EVAL_SEED_OFFSET, help="first held-out seed")
    parser.add_argument("--matcher", default="cnn_mobilenet_v2")
    parser.add_argument("--ibvs-gain", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=Path("reports/eval"))
    parser.add_argument("--reference", default=None,
                        help="label the final errors are compared with (default: the first checkpoint's)")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    args.checkpoints = {}
    for item in args.checkpoint:
        label, _, path = item.rpartition("=")
        path = Path(path)
        if not path.is_file():
            parser.error(f"--checkpoint {path} is not a file (train one with scripts/train_sac.py)")
        args.checkpoints[label or path.parent.name] = path
    if args.controllers is None:
        args.controllers = (["checkpoint"] if args.checkpoints else []) + ["expert", "ibvs", "random"]
    if "checkpoint" in args.controllers and not args.checkpoints:
        parser.error("controller 'checkpoint' needs --checkpoint PATH")
    labels = (list(args.checkpoints) if "checkpoint" in args.controllers else []) + \
        [c for c in args.controllers if c != "checkpoint"]
    if args.reference is None:
        args.reference = labels[0]
    elif args.reference not in labels:
        parser.error(f"--reference {args.reference!r} is none of the evaluated labels {labels}")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "config.json").write_text(json.dumps(vars(args), default=str, indent=2))
    env = make_servo_env(args.matcher)
    results, episodes_by_name = {}, {}
    try:
        runs = [(label, "checkpoint", path) for label, path in args.checkpoints.items()
                if "checkpoint" in args.controllers]
        runs += [(name, name, None) for name in args.controllers if name != "checkpoint"]
        for name, controller, checkpoint in runs:
            policy = make_controller(controller, env, checkpoint=checkpoint, ibvs_gain=args.ibvs_gain)
            summary, episodes = evaluate(env, policy, args.episodes, args.seed_offset, desc=name, record_first=True)
            results[name] = summary
            episodes_by_name[name] = episodes
            first = episodes[0]
            idx = pick_frames(len(first.frames))
            save_servo_strip(args.out / f"strip_{name}.png", [first.frames[i] for i in idx], idx, first.template,
                             (128.0, 128.0), [first.true_px[i] for i in idx],
                             matched_px=[first.matched_px[i] for i in idx], scores=[first.scores[i] for i in idx],
                             title=f"{name}, seed {first.seed}")
            print(json.dumps({"controller": name, **summary}))
    finally:
        env.close()
    comparison = final_error_comparison(episodes_by_name, args.reference)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    (args.out / "final_error.json").write_text(json.dumps(dict(reference=args.reference, **comparison), indent=2))
    (args.out / "results.md").write_text(markdown_table(results) + "\n" + final_error_table(comparison, args.reference))
    print(json.dumps({"final_px_error": comparison, "reference": args.reference}))
    print(json.dumps(results))
    return results


if __name__ == "__main__":
    main()
