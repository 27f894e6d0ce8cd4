"""Benchmark the 3-axis state's scale error e_s against the camera height (realistic scenes).

    python scripts/bench/benchmark_scale.py [--scenes 60] [--out reports/scale]

For each scene (seeds from --seed) the wrist camera looks down from the goal's xy at heights
around the goal height (``--offsets-cm``), under the episode's randomised lighting and with its
clutter (``UR5eVisualServoEnv.views_above_goal``). Each scale source (``servo_state.SCALE_SOURCES``)
gives e_s on every view: ``matcher`` = log sigma - log sigma* from the ``scale`` preset's
template scales, ``goal_registration`` = the wrist image registered on the goal image. The truth is
the table plane's log(h* / h) (h* = 0.30 m; the target's own top is at most 3 cm higher, so its
scale differs from the table's by up to 0.01 in log at 2 cm; both are 0 at the goal).

Printed per source and height offset: the median and 90th-percentile |e_s - truth|; the share of
scenes whose e_s has the right sign (what servoing the height on e_s needs); the share whose e_s
changes sign within +-1 cm of the goal height (a height servo on e_s then stops within 1 cm,
``HEIGHT_TOL``); ms per estimate (the matcher's own time excluded for the registration). Writes
e_s_vs_height.png (median and 10-90 % band against the height), registration_views.png (what the
registration compared in the first scene at three heights: the wrist window, the goal window
resampled by the chosen sigma, NCC against log sigma), results.json and config.json to --out.
Last line: JSON ``{"sources": {NAME: {...}}}``.
"""

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import _paths  # noqa: F401,E402  (scripts/ on sys.path)
import _runtime_env  # (before torch)

import gymnasium as gym  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

import tasks  # noqa: E402
from pipeline.perception import make_matcher  # noqa: E402
from pipeline.perception.goal_registration import GoalRegistration, RegistrationCurve  # noqa: E402
from pipeline.servo_state import SCALE_SOURCES  # noqa: E402
from pipeline.viz import save_registration_views  # noqa: E402
from tasks.ur5e import HOME_CAMERA_HEIGHT  # noqa: E402


@dataclass
class ScaleArgs:
    scenes: int = 60
    """Scenes (one per seed)."""
    seed: int = 1000
    """First scene's seed."""
    offsets_cm: tuple[float, ...] = tuple(np.round(np.arange(-4.0, 4.01, 0.5), 1))
    """Camera heights relative to the goal height (cm)."""
    out: Path = Path("reports/scale")
    """Output directory."""
    threads: int = 2
    """Torch CPU threads."""


def pictured_offsets(offsets_cm) -> list[int]:
    """Indices of the heights drawn in registration_views.png: -2, 0 and +2 cm where offered, else the
    lowest, middle and highest offsets."""
    offsets = list(offsets_cm)
    if all(d in offsets for d in (-2.0, 0.0, 2.0)):
        return [offsets.index(d) for d in (-2.0, 0.0, 2.0)]
    order = np.argsort(offsets)
    return sorted({int(order[0]), int(order[len(order) // 2]), int(order[-1])})


def scale_errors(args: ScaleArgs) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, float],
                                           list[tuple[str, RegistrationCurve, float]]]:
    """Heights (m), e_s per source (scenes, heights), ms per estimate per source, and the first
    scene's registrations at ``pictured_offsets`` (label, curve, true log sigma)."""
    env = gym.make(tasks.ENV_ID, variant="realistic", obs_mode="rgb")
    task = env.unwrapped
    matcher, registration = make_matcher("scale"), GoalRegistration()
    heights = HOME_CAMERA_HEIGHT + np.asarray(args.offsets_cm) / 100
    errors = {source: np.zeros((args.scenes, len(heights))) for source in SCALE_SOURCES}
    seconds = dict.fromkeys(SCALE_SOURCES, 0.0)
    pictured, views = pictured_offsets(args.offsets_cm), []
    for scene in tqdm(range(args.scenes), desc="scenes", unit="scene"):
        obs, _ = env.reset(seed=args.seed + scene)
        prepared = matcher.prepare(obs["extra"]["template"])
        goal = matcher.match_with_scale(obs["extra"]["goal_image"], prepared)
        goals = registration.prepare(obs["extra"]["goal_image"])
        for k, view in enumerate(task.views_above_goal(heights)):
            t0 = time.perf_counter()
            match = matcher.match_with_scale(view, prepared)
            t1 = time.perf_counter()
            registered, _ = registration.log_scale(view, goals, match[:, :2], goal[:, :2])
            t2 = time.perf_counter()
            errors["matcher"][scene, k] = float(match[0, 3].log() - goal[0, 3].log())
            errors["goal_registration"][scene, k] = float(registered[0])
            seconds["matcher"] += t1 - t0
            seconds["goal_registration"] += t2 - t1
            if scene == 0 and k in pictured:
                curve = registration.curve(view[0], goals[0], match[0, :2], goal[0, :2])
                if curve is not None:
                    views.append((f"{args.offsets_cm[k]:+.1f} cm", curve, float(np.log(HOME_CAMERA_HEIGHT / heights[k]))))
    env.close()
    count = args.scenes * len(heights)
    return heights, errors, {source: 1000 * s / count for source, s in seconds.items()}, views


def summary(heights: np.ndarray, e_s: np.ndarray, ms: float, offsets_cm) -> dict:
    """The figures of one source (see the module docstring)."""
    truth = np.log(HOME_CAMERA_HEIGHT / heights)
    error = np.abs(e_s - truth)  # NaN (no registration possible) counts as wrong below
    sign_ok = np.sign(e_s) == np.sign(truth)
    below, above = [int(np.argmin(np.abs(np.asarray(offsets_cm) - d))) for d in (-1.0, 1.0)]
    stops_within_1cm = (e_s[:, below] > 0) & (e_s[:, above] < 0)
    away = np.abs(np.asarray(offsets_cm)) >= 1.0
    return dict(
        ms_per_estimate=round(ms, 2),
        median_abs_error=round(float(np.nanmedian(error)), 4),
        p90_abs_error=round(float(np.nanpercentile(error, 90)), 4),
        right_sign_1cm_or_more=round(float(sign_ok[:, away].mean()), 3),
        sign_change_within_1cm=round(float(stops_within_1cm.mean()), 3),
        no_estimate=int(np.isnan(e_s).sum()),
        by_offset_cm={f"{d:+.1f}": dict(median=round(float(np.nanmedian(e_s[:, k])), 4),
                                        p90_abs_error=round(float(np.nanpercentile(error[:, k], 90)), 4))
                      for k, d in enumerate(offsets_cm)},
    )


def save_plot(path: Path, heights: np.ndarray, errors: dict[str, np.ndarray]) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    cm = 100 * (heights - HOME_CAMERA_HEIGHT)
    ax.plot(cm, np.log(HOME_CAMERA_HEIGHT / heights), "k--", label="table plane, log(h*/h)")
    for source, e_s in errors.items():
        lo, mid, hi = np.nanpercentile(e_s, [10, 50, 90], axis=0)
        ax.plot(cm, mid, label=f"{source} (median)")
        ax.fill_between(cm, lo, hi, alpha=0.25)
    ax.axvspan(-1, 1, color="green", alpha=0.08, label="height tolerance")
    ax.set_xlabel("camera height - goal height (cm)")
    ax.set_ylabel("e_s (log scale ratio)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    args = _runtime_env.parse_cli(ScaleArgs, __file__, args=argv, description=__doc__)
    if args.scenes < 1:
        raise SystemExit("benchmark_scale: --scenes must be >= 1")
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "config.json").write_text(json.dumps(asdict(args), default=str, indent=2))
    heights, errors, ms, views = scale_errors(args)
    results = {"sources": {source: summary(heights, errors[source], ms[source], args.offsets_cm)
                           for source in SCALE_SOURCES}}
    save_plot(args.out / "e_s_vs_height.png", heights, errors)
    if views:
        save_registration_views(args.out / "registration_views.png", views,
                                title=f"scene seed {args.seed}: the wrist image registered on the goal image")
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    for source, figures in results["sources"].items():
        print(source, json.dumps({k: v for k, v in figures.items() if k != "by_offset_cm"}))
    print(json.dumps(results))
    return results


if __name__ == "__main__":
    main()
