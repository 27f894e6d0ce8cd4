"""The paper's third claim, measured: SAC on the matcher state against end-to-end pixel SAC.

    python scripts/bench/ablate_perception.py --seeds 3 --online-episodes 100 --out runs/ablate_perception
    python scripts/bench/ablate_perception.py --seeds 1 --online-episodes 30 --eval-every 10 --eval-episodes 10
    python scripts/bench/ablate_perception.py --seeds 3 --only-seeds 2 ...   # one seed in another process, then rerun

Trains, from scratch, at the same online-episode budget and with the same seeds, per seed:
(a) ``state``: SAC on the matcher state s(t) = (e_x, e_y, gamma, a(t-1)) (``train_sac.py``'s run);
(b) ``pixels``: the DrQ-style pixel agent on the wrist and goal images plus a(t-1)
(``train_sac.py --agent pixels``). Both through ``pipeline.rl.train.train``, on the default scenes,
held-out evaluations every ``--eval-every`` online episodes. There is no warm-started pair: the
pixel agent cannot be warm-started from the demos (their images are video; see pipeline.rl.drq).

Runs go to ``<out>/<arm>_seed<S>/`` (train_sac.py's files); a rerun with the same arguments skips
finished runs and resumes interrupted ones. Writes ``<out>/ablation_config.json`` (these arguments),
``success_vs_episodes.png`` (held-out success against online episodes: mean over seeds, band
min..max over seeds), ``table.md`` and ``ablation.json``; the last printed line is that JSON:
``{"state": {...}, "pixels": {...}}`` with per arm ``episodes_to_80pct`` (the first evaluation at
which the seed-mean held-out success reaches 80 %, or null; per seed in
``episodes_to_80pct_per_seed``), ``final_success_rate`` (final evaluation, mean over seeds),
``final_success_ci`` (95 % interval from a bootstrap over seeds, then episodes within each seed),
``median_final_px`` (median over seeds of each final evaluation's median), ``env_steps``
(mean over seeds), ``wall_clock_s`` (mean per run, training and evaluations), ``s_per_episode``
and ``ms_per_update`` (mean over the run's updates).
"""

import csv
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import _paths  # noqa: F401,E402  (scripts/ on sys.path)
import _runtime_env  # noqa: E402  (before torch)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from pipeline.rl.drq import PixelConfig  # noqa: E402
from pipeline.rl.sac import SACConfig  # noqa: E402
from pipeline.rl.train import EPISODE_LOG, EVAL_LOG, TrainConfig, train  # noqa: E402

ARMS = ("state", "pixels")
WALL_CLOCK = "ablation_wall_clock.json"
BOOTSTRAP_SAMPLES = 10_000


@dataclass
class AblateArgs:
    seeds: int = 3
    """Seeds per arm (0 .. seeds-1)."""
    online_episodes: int = 100
    """Online training episodes of every run (the equal budget)."""
    out: Path = Path("runs/ablate_perception")
    """Output directory."""
    arms: tuple[Literal[ARMS], ...] = ARMS
    """Arms to run (the report covers those present)."""
    eval_every: int = 10
    """Online episodes between held-out evaluations (the curve's resolution)."""
    eval_episodes: int = 20
    """Held-out episodes per periodic evaluation."""
    final_eval_episodes: int = 50
    """Held-out episodes of each run's final evaluation."""
    learning_starts: int = 1000
    """Random-action env steps before the first update (both arms)."""
    max_episode_steps: int | None = None
    """Horizon override of training and evaluation episodes (None: the task's 200 steps); 50 makes
    the pixel arm affordable on a CPU (docs/design.md, "Perception ablation")."""
    state_sac: SACConfig = field(default_factory=SACConfig)
    """SAC of the matcher-state arm (the project's defaults: UTD 4, batch 256)."""
    pixel_sac: SACConfig = field(default_factory=lambda: SACConfig(utd_ratio=1, batch_size=128))
    """SAC of the pixel arm (UTD 1 as DrQ; batch 128 to fit the CPU, docs/design.md)."""
    pixels: PixelConfig = field(default_factory=PixelConfig)
    """The pixel agent's images and encoder."""
    threads: int = 1
    """Torch CPU threads."""
    only_seeds: tuple[int, ...] = ()
    """Train only these seeds (of 0 .. seeds-1) and write no report: split the runs across processes
    or machines sharing --out (each seed in one process only), then rerun without it for the report
    (finished runs are skipped)."""


def run_config(args: AblateArgs, arm: str, seed: int) -> TrainConfig:
    return TrainConfig(out=args.out / f"{arm}_seed{seed}", agent=arm, demos=None, online_episodes=args.online_episodes,
                       seed=seed, learning_starts=args.learning_starts, eval_every=args.eval_every,
                       eval_episodes=args.eval_episodes, final_eval_episodes=args.final_eval_episodes,
                       max_episode_steps=args.max_episode_steps, pixels=args.pixels,
                       sac=args.state_sac if arm == "state" else args.pixel_sac)


def run(cfg: TrainConfig) -> None:
    """Train (or resume) one run unless it is finished; add its wall-clock to ``WALL_CLOCK``."""
    final = cfg.out / "final_eval.json"
    if final.exists() and json.loads(final.read_text())["online_episodes"] == cfg.online_episodes:
        return
    clock = cfg.out / WALL_CLOCK
    seconds = json.loads(clock.read_text())["seconds"] if clock.exists() else 0.0
    start = time.perf_counter()
    result = train(cfg)
    clock.write_text(json.dumps({"seconds": seconds + time.perf_counter() - start}))
    if result["interrupted"]:
        sys.exit(f"ablate_perception: interrupted in {cfg.out}; rerun the same command to resume")


def rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def first_at_least(xs, ys, level: float = 0.8):
    return next((int(x) for x, y in zip(xs, ys) if y >= level - 1e-9), None)


def bootstrap_ci(rates: list[float], episodes: list[int], seed: int = 0) -> list[float]:
    """95 % percentile interval of the mean success: resample seeds, then each seed's episodes
    (a binomial draw at that seed's rate)."""
    rng = np.random.default_rng(seed)
    rates, episodes = np.asarray(rates), np.asarray(episodes)
    picks = rng.integers(0, len(rates), (BOOTSTRAP_SAMPLES, len(rates)))
    means = (rng.binomial(episodes[picks], rates[picks]) / episodes[picks]).mean(1)
    return [round(float(q), 3) for q in np.percentile(means, [2.5, 97.5])]


def arm_summary(args: AblateArgs, arm: str) -> tuple[dict, dict]:
    """(the arm's JSON summary, its curve {x, mean, low, high})."""
    curves, finals, clocks, update_ms, per_episode = [], [], [], [], []
    for seed in range(args.seeds):
        out = args.out / f"{arm}_seed{seed}"
        evals = rows(out / EVAL_LOG)
        curves.append(([int(r["online_episodes"]) for r in evals], [float(r["success_rate"]) for r in evals]))
        finals.append(json.loads((out / "final_eval.json").read_text()))
        clocks.append(json.loads((out / WALL_CLOCK).read_text())["seconds"])
        episodes = rows(out / EPISODE_LOG)
        updates = sum(int(r["updates"]) for r in episodes)
        update_ms.append(1e3 * sum(float(r["update_seconds"]) for r in episodes) / max(updates, 1))
        per_episode.append(sum(float(r["seconds"]) for r in episodes) / len(episodes))
    x = curves[0][0]
    if any(c[0] != x for c in curves):
        raise ValueError(f"{arm}: the runs were evaluated at different episodes {[c[0] for c in curves]}")
    ys = np.array([c[1] for c in curves])
    rates = [f["eval_success_rate"] for f in finals]
    summary = dict(
        seeds=args.seeds, online_episodes=args.online_episodes,
        episodes_to_80pct=first_at_least(x, ys.mean(0)),
        episodes_to_80pct_per_seed=[first_at_least(x, y) for y in ys],
        final_success_rate=round(float(np.mean(rates)), 3),
        final_success_ci=bootstrap_ci(rates, [f["eval_episodes"] for f in finals]),
        final_success_per_seed=rates,
        median_final_px=round(float(np.median([f["eval_median_final_px_error"] for f in finals])), 2),
        env_steps=round(float(np.mean([f["env_steps"] for f in finals]))),
        wall_clock_s=round(float(np.mean(clocks)), 1),
        s_per_episode=round(float(np.mean(per_episode)), 2),
        ms_per_update=round(float(np.mean(update_ms)), 1))
    return summary, dict(x=x, mean=ys.mean(0), low=ys.min(0), high=ys.max(0))


def save_curves(path: Path, curves: dict[str, dict], seeds: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    labels = {"state": "SAC on the matcher state", "pixels": "pixel SAC (DrQ-style)"}
    for arm, c in curves.items():
        line, = ax.plot(c["x"], c["mean"], marker="o", ms=3, label=labels[arm])
        ax.fill_between(c["x"], c["low"], c["high"], color=line.get_color(), alpha=0.2)
    ax.axhline(0.8, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("online episodes")
    ax.set_ylabel("held-out success rate")
    ax.set_ylim(-0.03, 1.03)
    ax.set_title(f"mean over {seeds} seed(s), band: min..max over seeds", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table(summaries: dict[str, dict]) -> str:
    lines = ["| arm | seeds | online episodes | final success [95% CI] | median final px | episodes to 80% "
             "| env steps | wall-clock per run (min) | s per episode | ms per update |", "|---" * 10 + "|"]
    for arm, s in summaries.items():
        lo, hi = s["final_success_ci"]
        lines.append(f"| {arm} | {s['seeds']} | {s['online_episodes']} | {s['final_success_rate']:.2f} [{lo:.2f}, "
                     f"{hi:.2f}] | {s['median_final_px']:.1f} | {s['episodes_to_80pct'] or '-'} | {s['env_steps']} | "
                     f"{s['wall_clock_s'] / 60:.1f} | {s['s_per_episode']:.1f} | {s['ms_per_update']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    args = _runtime_env.parse_cli(AblateArgs, __file__, args=argv, description=__doc__)
    if args.seeds < 1 or args.online_episodes < 1:
        sys.exit("ablate_perception: --seeds and --online-episodes must be >= 1")
    if not set(args.only_seeds) <= set(range(args.seeds)):
        sys.exit(f"ablate_perception: --only-seeds {args.only_seeds} must lie in 0 .. {args.seeds - 1} (--seeds)")
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.only_seeds:
        (args.out / "ablation_config.json").write_text(json.dumps(asdict(args), default=str, indent=2))
    for seed in args.only_seeds or range(args.seeds):
        for arm in args.arms:
            run(run_config(args, arm, seed))
    if args.only_seeds:
        print(f"ablate_perception: seeds {args.only_seeds} done; rerun without --only-seeds for the report")
        return {}
    results = {arm: arm_summary(args, arm) for arm in args.arms}
    summaries = {arm: s for arm, (s, _) in results.items()}
    save_curves(args.out / "success_vs_episodes.png", {arm: c for arm, (_, c) in results.items()}, args.seeds)
    (args.out / "table.md").write_text(table(summaries))
    (args.out / "ablation.json").write_text(json.dumps(summaries, indent=2))
    print(table(summaries))
    print(json.dumps(summaries))
    return summaries


if __name__ == "__main__":
    main()
