"""The whole pipeline at a small size (about 20 minutes on 2 CPU cores), into one report folder:

1. collect expert demonstrations (mink IK expert, DART noise) into a LeRobot v3 dataset;
2. BC warm start + online SAC fine-tuning on the matcher state;
3. SAC from scratch with the same online budget;
4. evaluation on held-out seeds: BC only, BC + SAC, SAC from scratch, the privileged expert,
   IBVS (proportional law on the matcher output), random;
5. ``<out>/README.md`` with the table, the final pixel errors side by side (BC only is the
   reference), the training curves and servoing strips.

    python scripts/demo.py --out reports/demo            # what `make demo` runs
"""

import json
import shutil
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import _runtime_env  # noqa: E402  (before torch)
sys.path.insert(0, str(Path(__file__).resolve().parent))

import collect_demos  # noqa: E402
import evaluate as evaluate_script  # noqa: E402

from pipeline.evaluation import final_error_table, markdown_table  # noqa: E402
from pipeline.rl.sac import SACConfig  # noqa: E402
from pipeline.rl.train import TrainConfig, train  # noqa: E402


@dataclass
class DemoArgs:
    out: Path = Path("reports/demo")
    """Report folder (replaced if it exists)."""
    demos: int = 20
    """Expert episodes to record."""
    online_episodes: int = 30
    """Online SAC episodes per training run."""
    eval_episodes: int = 20
    """Held-out episodes per controller (the training curves' evaluations use at most 10)."""
    max_episode_steps: int | None = None
    """Horizon of the training runs' episodes (None: the task's 200 steps); small values make a smoke test."""
    sac: SACConfig = field(default_factory=SACConfig)
    """SAC settings of both training runs (pretraining steps, batch size, ...)."""
    seed: int = 0
    """Seed of the demos and of the training runs."""
    skip_scratch: bool = False
    """Leave out SAC from scratch (saves ~7 min)."""
    verbose: bool = False
    """Let third-party warnings and logs through."""


def main(argv=None):
    args = _runtime_env.parse_cli(DemoArgs, __file__, args=argv, description=__doc__)
    if args.out.exists():
        print(f"demo: replacing the previous report in {args.out}")
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    (args.out / "config.json").write_text(json.dumps(asdict(args), default=str, indent=2))

    print("== 1/4 expert demonstrations")
    demos = args.out / "demos"
    collection = collect_demos.main(["--episodes", str(args.demos), "--root", str(demos), "--seed", str(args.seed)])
    runs = {"warm": True} | ({} if args.skip_scratch else {"scratch": False})
    trained = {}
    for name, warm in runs.items():
        print(f"== 2/4 SAC ({'BC warm start' if warm else 'from scratch'})")
        trained[name] = train(TrainConfig(out=args.out / name, bc_warmstart=warm, demos=demos if warm else None,
                                          online_episodes=args.online_episodes, seed=args.seed, eval_every=10,
                                          eval_episodes=min(10, args.eval_episodes),
                                          final_eval_episodes=args.eval_episodes,
                                          max_episode_steps=args.max_episode_steps, sac=args.sac))
    print("== 3/4 evaluation")
    checkpoints = [f"bc_only={args.out / 'warm' / 'agent_bc.pt'}", f"bc_sac={args.out / 'warm' / 'agent.pt'}"]
    if "scratch" in trained:
        checkpoints.append(f"sac_scratch={args.out / 'scratch' / 'agent.pt'}")
    results = evaluate_script.main(["--checkpoint", *checkpoints, "--episodes", str(args.eval_episodes),
                                    "--out", str(args.out / "eval")])
    final_error = json.loads((args.out / "eval" / "final_error.json").read_text())
    final_error.pop("reference")
    print("== 4/4 report")
    report = args.out / "README.md"
    lines = [f"# Visual-servoing pipeline demo (seed {args.seed})", "",
             f"Demonstrations: {collection['episodes']} expert episodes, success {collection['success_rate']:.2f}, "
             f"median final error {collection['median_final_px_error']:.2f} px "
             f"({collection['episodes_per_min']} episodes/min). Online budget: {args.online_episodes} episodes.", "",
             f"## Held-out evaluation ({args.eval_episodes} episodes each)", "", markdown_table(results),
             f"Final pixel error, BC only {final_error['bc_only']['median_px']:.2f} px -> BC + SAC "
             f"{final_error['bc_sac']['median_px']:.2f} px (medians on the same seeds):", "",
             final_error_table(final_error, "bc_only"), "## Training curves", ""]
    for name in trained:
        for plot in ("return_vs_episodes.png", "alpha_loss_vs_episodes.png", "success_vs_episodes.png"):
            if (args.out / name / plot).exists():
                lines.append(f"![{name} {plot}]({name}/{plot})")
        lines.append("")
    lines += ["## Servoing (first held-out episode; + desired, o true target, x match)", ""]
    lines += [f"![{name}](eval/strip_{name}.png)" for name in results]
    report.write_text("\n".join(lines) + "\n")
    summary = dict(report=str(report), demos=collection, trained={k: {m: v[m] for m in v if m.startswith("eval_")}
                                                                  for k, v in trained.items()}, evaluation=results,
                   final_error=final_error)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
