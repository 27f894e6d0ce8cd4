"""Train over seeds and variants, one run directory each, and gather the results into one table.

    python scripts/sweep.py --seeds 0 1 2 --bc-warmstart --demos datasets/default_demos --out runs/sweep
    python scripts/sweep.py --seeds 0 1 2 --ray auto --bc-warmstart --demos datasets/default_demos

Run ``<out>/<variant>_seed<S>/`` is a normal train_sac.py run directory. Without ``--ray`` the runs
go one after another here; with ``--ray`` each is a Ray task (one CPU) on any node, trained in a
scratch directory there, its files sent back and written here (no shared filesystem; the demo
dataset travels with the task). Writes ``<out>/results.json`` and ``<out>/results.md`` (per run, and
mean +- std over seeds per variant); last printed line: JSON of all runs.
"""

import json
import sys
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import _runtime_env  # (before torch)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from pipeline.data import DatasetNotIntactError, require_intact  # noqa: E402
from pipeline.distributed import connect, ray_sweep, with_ray_default  # noqa: E402
from pipeline.rl.train import TrainConfig, train  # noqa: E402
from tasks import Variant  # noqa: E402

METRICS = ("eval_success_rate", "eval_median_final_px_error", "eval_median_steps_to_threshold")


@dataclass
class SweepArgs(TrainConfig):
    """One training config (the flags of train_sac.py) applied to every (variant, seed)."""

    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds."""
    variants: tuple[Variant, ...] = ("default",)
    """Task variants."""
    ray: str | None = None
    """Run on Ray: ``--ray`` alone starts a local instance (one CPU per run), ``--ray auto`` or
    ``--ray HOST:PORT`` joins a cluster."""
    verbose: bool = False
    """Let third-party warnings and logs through."""

    def __post_init__(self):
        if self.out is None:
            self.out = Path("runs") / "sweep"
        super().__post_init__()


def configs_of(args: SweepArgs) -> list[TrainConfig]:
    base = TrainConfig(**{f.name: getattr(args, f.name) for f in fields(TrainConfig)})
    return [replace(base, variant=variant, seed=seed, out=args.out / f"{variant}_seed{seed}")
            for variant in args.variants for seed in args.seeds]


def markdown(results: dict[str, dict], configs: list[TrainConfig]) -> str:
    lines = ["| run | success | median final px | median steps to threshold |", "|---|---|---|---|"]
    for config in configs:
        r = results[config.out.name]
        lines.append(f"| {config.out.name} | " + " | ".join(f"{r.get(m)}" for m in METRICS) + " |")
    lines += ["", "| variant | runs | " + " | ".join(f"{m} (mean +- std)" for m in METRICS) + " |",
              "|---|---|" + "---|" * len(METRICS)]
    for variant in dict.fromkeys(c.variant for c in configs):
        rows = [results[c.out.name] for c in configs if c.variant == variant]
        cells = []
        for m in METRICS:
            values = [r[m] for r in rows if r.get(m) is not None]
            cells.append(f"{np.mean(values):.3f} +- {np.std(values):.3f}" if values else "-")
        lines.append(f"| {variant} | {len(rows)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    args = _runtime_env.parse_cli(SweepArgs, __file__, args=with_ray_default(sys.argv[1:] if argv is None else argv), description=__doc__)
    configs = configs_of(args)
    taken = [c.out for c in configs if (c.out / "checkpoint.pt").exists()]
    if taken:
        sys.exit(f"sweep: {', '.join(map(str, taken))} already hold runs; choose another --out")
    if args.bc_warmstart and (args.demos is None or not (args.demos / "meta" / "info.json").is_file()):
        sys.exit(f"sweep: --demos {args.demos} is not a LeRobot dataset; record one with scripts/collect_demos.py")
    if args.bc_warmstart:
        try:
            require_intact(args.demos)
        except DatasetNotIntactError as error:
            sys.exit(f"sweep: {error}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "config.json").write_text(json.dumps(asdict(args), default=str, indent=2))
    results = {}
    if args.ray is not None:
        connect(args.ray, num_cpus=len(configs))
        for config, result in ray_sweep(configs, train):
            results[config.out.name] = result
            print(json.dumps({"run": config.out.name, **{m: result.get(m) for m in METRICS}}))
    else:
        torch.set_num_threads(1)
        for config in configs:
            results[config.out.name] = train(config)
            print(json.dumps({"run": config.out.name, **{m: results[config.out.name].get(m) for m in METRICS}}))
    (args.out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    (args.out / "results.md").write_text(markdown(results, configs))
    print(json.dumps(results, default=str))
    return results


if __name__ == "__main__":
    main()
