"""Where online RL earns its keep: BC against BC + SAC by demo budget and demonstrator, and speed.

    python scripts/bench/online_rl_study.py                                   # the whole grid (hours)
    python scripts/bench/online_rl_study.py --cells realistic:expert:1 --seeds 0 --online-episodes 100

A cell is ``VARIANT:DEMONSTRATOR:N``: N demos recorded by that demonstrator (``collect_demos.py
--demonstrator``; the variant's recipe otherwise, DART noise included), for training seed s from demo
seeds 1000 s, 1000 s + 1, ... (so the seeds differ in their demos too, which at 1 demo is most of the
variance). Per (cell, seed): ``train_sac.py --bc-warmstart`` for ``--online-episodes`` (held-out
evaluations every ``--eval-every``), then BC alone (``agent_bc.pt``) and BC + SAC on the same
``--final-episodes`` held-out seeds. Per (variant, demonstrator): the demonstrator itself on those
seeds, and the time-optimal bound of each episode: the fewest steps in which any policy under the
speed limit can bring the image error under the threshold. At MAX_SPEED the target moves at most
v = MAX_SPEED dt / Z / tan(fov / 2) (normalised image units per step, Z the camera's height above the
target, the nominal focal length) along each image axis, so from an initial error e0 it takes at least
(||e0|| / sqrt(2) - E_THRESH) / v steps (the larger axis is at least ||e0|| / sqrt(2); the velocity
loop's lag and a 3-axis variant's height only add to it).

Resumable: a finished run (``final_eval.json``), an evaluation or a dataset is never redone; an
interrupted run resumes from its checkpoint. Writes ``<out>/results.json``, ``<out>/results.md`` and
``<out>/curves_<variant>_<demonstrator>.png`` (held-out success and median final px against online
episodes, a band over seeds per demo count); last printed line: JSON of the table rows.
"""

import csv
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import _paths  # noqa: F401  (scripts/ on sys.path)
import _runtime_env  # (before torch)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import collect_demos  # noqa: E402
from pipeline.data.collect import CollectConfig, demonstration_episodes  # noqa: E402
from pipeline.data.schema import TRUTH_NAMES  # noqa: E402
from pipeline.demonstrators import DEMONSTRATORS  # noqa: E402
from pipeline.evaluation import EVAL_SEED_OFFSET, evaluate, make_controller  # noqa: E402
from pipeline.recipes import RECIPES  # noqa: E402
from pipeline.rl.train import EVAL_LOG, TrainConfig, train  # noqa: E402
from pipeline.servo_env import make_servo_env  # noqa: E402
from pipeline.stats import wilson_interval  # noqa: E402
from tasks.ur5e import WRIST_CAMERA_FOV, UR5eWristCam  # noqa: E402
from tasks.visual_servo import CONTROL_FREQ, UR5eVisualServoEnv  # noqa: E402

DEFAULT_CELLS = (*(f"{v}:expert:{n}" for v in ("realistic", "hard") for n in (1, 3, 10, 30)), "default:expert:1",
                 "realistic:ibvs:10", "realistic:operator:10", "default:ibvs:10", "default:operator:10")
DEMO_SEED_STRIDE = 1000
TRUE_ERROR = [TRUTH_NAMES.index(f"true_error_{a}") for a in "xy"]
CAMERA_Z, TARGET_Z = TRUTH_NAMES.index("camera_z"), TRUTH_NAMES.index("target_z")
STEP_METRES = UR5eWristCam.MAX_SPEED / CONTROL_FREQ
"""The farthest the camera moves along one axis in one control step at the speed limit (m)."""


def bound_steps(truth: np.ndarray) -> float:
    """The time-optimal bound (module docstring) from an episode's first privileged truth row."""
    image_speed = STEP_METRES / (truth[CAMERA_Z] - truth[TARGET_Z]) / np.tan(WRIST_CAMERA_FOV / 2)
    return max(0.0, float(np.linalg.norm(truth[TRUE_ERROR])) / np.sqrt(2) - UR5eVisualServoEnv.E_THRESH) / image_speed


@dataclass
class StudyArgs:
    cells: tuple[str, ...] = DEFAULT_CELLS
    """``VARIANT:DEMONSTRATOR:N`` cells (see the module docstring)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds (each with its own demos)."""
    online_episodes: int = 200
    """Online episodes per run."""
    eval_every: int = 40
    """Online episodes between held-out evaluations (the curves' points)."""
    eval_episodes: int = 20
    """Held-out episodes per curve point."""
    final_episodes: int = 100
    """Held-out episodes of the final BC, BC + SAC and demonstrator evaluations."""
    out: Path = Path("reports/online_rl_study")
    verbose: bool = False
    """Let third-party warnings and logs through."""


def parse_cell(cell: str) -> tuple[str, str, int]:
    parts = cell.split(":")
    variant, demonstrator, count = parts if len(parts) == 3 else ("", "", "")
    if variant not in RECIPES or demonstrator not in DEMONSTRATORS or not count.isdigit() or int(count) < 1:
        raise ValueError(f"cell {cell!r}: expected VARIANT:DEMONSTRATOR:N with a variant of {', '.join(RECIPES)}, "
                         f"a demonstrator of {', '.join(DEMONSTRATORS)} and N >= 1")
    return variant, demonstrator, int(count)


def cached(path: Path, compute) -> dict:
    """``path``'s JSON, computed and written first if it is not there."""
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(compute(), indent=2))
    return json.loads(path.read_text())


def record_demos(root: Path, variant: str, demonstrator: str, count: int, seed: int) -> Path:
    if not (root / "meta/info.json").is_file():
        result = collect_demos.main(["--variant", variant, "--demonstrator", demonstrator, "--episodes", str(count),
                                     "--seed", str(DEMO_SEED_STRIDE * seed), "--root", str(root)])
        if collect_demos.exit_status(result) != 0:
            sys.exit(f"online_rl_study: recording {root} failed: {result}")
    return root


def demonstrator_eval(variant: str, demonstrator: str, episodes: int) -> dict:
    """The demonstrator (no DART noise) on the held-out seeds, with each episode's time-optimal bound."""
    config = CollectConfig.for_variant(variant, demonstrator=demonstrator, noise=0.0)
    seeds = [EVAL_SEED_OFFSET + i for i in range(episodes)]
    rows = []
    for episode in tqdm(demonstration_episodes(seeds, config), total=episodes, desc=f"{variant} {demonstrator}",
                        unit="episode", leave=False):
        rows.append(dict(success=episode.success, final_px_error=episode.final_px_error,
                         steps_to_threshold=episode.steps_to_threshold,
                         bound_steps=bound_steps(episode.frames[0]["truth"])))
        episode.frames.clear()
    return summary(rows) | dict(median_bound_steps=float(np.median([r["bound_steps"] for r in rows])))


def summary(rows: list[dict]) -> dict:
    steps = [r["steps_to_threshold"] for r in rows if r["steps_to_threshold"] is not None]
    successes = sum(r["success"] for r in rows)
    return dict(episodes=len(rows), success_rate=successes / len(rows),
                success_interval=wilson_interval(successes, len(rows)),
                median_final_px_error=float(np.median([r["final_px_error"] for r in rows])),
                median_steps_to_threshold=float(np.median(steps)) if steps else None)


def bc_eval(run: Path, train_config: TrainConfig, episodes: int) -> dict:
    env = make_servo_env(train_config.matcher, variant=train_config.variant, history=train_config.history,
                         relocalise=train_config.relocalise)
    try:
        result, evaluated = evaluate(env, make_controller("checkpoint", env, run / "agent_bc.pt"), episodes)
    finally:
        env.close()
    return result | dict(failed_seeds=[e.seed for e in evaluated if not e.success])


def run_cell(args: StudyArgs, variant: str, demonstrator: str, count: int, seed: int) -> dict:
    name = f"{variant}_{demonstrator}_{count}demos"
    demos = record_demos(args.out / "demos" / f"{name}_seed{seed}", variant, demonstrator, count, seed)
    run = args.out / "runs" / f"{name}_seed{seed}"
    config = TrainConfig.for_variant(variant, bc_warmstart=True, demos=demos, seed=seed, out=run,
                                     online_episodes=args.online_episodes, eval_every=args.eval_every,
                                     eval_episodes=args.eval_episodes, final_eval_episodes=args.final_episodes)
    sac = cached(run / "final_eval.json", lambda: train(config))
    bc = cached(run / "bc_eval.json", lambda: bc_eval(run, config, args.final_episodes))
    with open(run / EVAL_LOG) as log:
        curve = [dict(online_episodes=int(row["online_episodes"]), success_rate=float(row["success_rate"]),
                      median_final_px_error=float(row["median_final_px_error"])) for row in csv.DictReader(log)]
    return dict(variant=variant, demonstrator=demonstrator, demos=count, seed=seed,
                bc_success=bc["success_rate"], bc_px=bc["median_final_px_error"],
                bc_steps=bc["median_steps_to_threshold"], sac_success=sac["eval_success_rate"],
                sac_px=sac["eval_median_final_px_error"], sac_steps=sac["eval_median_steps_to_threshold"],
                curve=curve)


def mean_interval(values: list[float]) -> str:
    """Mean and 95 % t-interval half-width over seeds ('-' where a value is missing)."""
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    half = 0.0 if len(values) < 2 else {2: 12.71, 3: 4.30, 4: 3.18, 5: 2.78}.get(len(values), 2.0) * \
        float(np.std(values, ddof=1)) / np.sqrt(len(values))
    return f"{np.mean(values):.2f} ± {half:.2f}"


def table(rows: list[dict], demonstrators: dict) -> str:
    lines = ["| variant | demonstrator | demos | seeds | BC success | BC + SAC success | BC px | BC + SAC px | "
             "BC steps | BC + SAC steps | demonstrator success / px / steps | bound steps |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    groups = sorted({(r["variant"], r["demonstrator"], r["demos"]) for r in rows})
    for variant, demonstrator, count in groups:
        cell = [r for r in rows if (r["variant"], r["demonstrator"], r["demos"]) == (variant, demonstrator, count)]
        own = demonstrators[f"{variant}:{demonstrator}"]
        lines.append(f"| {variant} | {demonstrator} | {count} | {len(cell)} | "
                     + " | ".join(mean_interval([r[k] for r in cell]) for k in
                                  ("bc_success", "sac_success", "bc_px", "sac_px", "bc_steps", "sac_steps"))
                     + f" | {own['success_rate']:.2f} / {own['median_final_px_error']:.2f} / "
                       f"{own['median_steps_to_threshold']} | {own['median_bound_steps']:.1f} |")
    return "\n".join(lines)


def save_curves(out: Path, rows: list[dict]) -> list[Path]:
    paths = []
    for variant, demonstrator in sorted({(r["variant"], r["demonstrator"]) for r in rows}):
        fig, (success_ax, px_ax) = plt.subplots(1, 2, figsize=(10, 3.6))
        for count in sorted({r["demos"] for r in rows if (r["variant"], r["demonstrator"]) == (variant, demonstrator)}):
            cell = [r for r in rows if (r["variant"], r["demonstrator"], r["demos"]) == (variant, demonstrator, count)]
            steps = sorted(set.intersection(*(set(p["online_episodes"] for p in r["curve"]) for r in cell)))
            for ax, key in ((success_ax, "success_rate"), (px_ax, "median_final_px_error")):
                values = np.array([[next(p[key] for p in r["curve"] if p["online_episodes"] == s) for s in steps]
                                   for r in cell])
                line, = ax.plot(steps, values.mean(0), marker="o", label=f"{count} demos ({len(cell)} seeds)")
                ax.fill_between(steps, values.min(0), values.max(0), color=line.get_color(), alpha=0.2)
        success_ax.set(xlabel="online episodes", ylabel="held-out success", ylim=(-0.02, 1.02))
        px_ax.set(xlabel="online episodes", ylabel="median final error (px)", yscale="log")
        success_ax.legend(fontsize=8)
        fig.suptitle(f"{variant}, demos by {demonstrator}: BC (0 online episodes) to BC + SAC; band = seeds' range")
        fig.tight_layout()
        paths.append(out / f"curves_{variant}_{demonstrator}.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


def main(argv=None) -> list[dict]:
    args = _runtime_env.parse_cli(StudyArgs, __file__, args=argv, description=__doc__)
    try:
        cells = [parse_cell(cell) for cell in args.cells]
    except ValueError as error:
        sys.exit(f"online_rl_study: {error}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "study_config.json").write_text(json.dumps(asdict(args), indent=2, default=str))
    demonstrators = {f"{v}:{d}": cached(args.out / "demonstrators" / f"{v}_{d}.json",
                                        lambda v=v, d=d: demonstrator_eval(v, d, args.final_episodes))
                     for v, d in dict.fromkeys((v, d) for v, d, _ in cells)}
    rows = [run_cell(args, *cell, seed) for cell in tqdm(cells, desc="cells", unit="cell") for seed in args.seeds]
    (args.out / "results.json").write_text(json.dumps(dict(rows=rows, demonstrators=demonstrators), indent=2))
    markdown = table(rows, demonstrators)
    (args.out / "results.md").write_text(markdown + "\n")
    save_curves(args.out, rows)
    print(markdown)
    print(json.dumps([{k: v for k, v in row.items() if k != "curve"} for row in rows]))
    return rows


if __name__ == "__main__":
    main()
