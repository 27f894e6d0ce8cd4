"""Pictures people look at: servoing strips with the match marked, training curves.

All image coordinates are continuous pixels with the origin at the image's top-left corner.
"""

from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

if TYPE_CHECKING:
    from pipeline.perception.goal_registration import RegistrationCurve


def _saved(fig, path: Path, dpi: int = 110, top_in: float = 0.0) -> Path:
    """Lay out ``fig`` (``top_in`` inches kept free at the top, for a suptitle), write it to ``path``
    (folders made) and close it."""
    fig.tight_layout(rect=(0, 0, 1, 1 - top_in / fig.get_figheight()))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def save_servo_strip(path: Path, frames: Sequence[np.ndarray], steps: Sequence[int], template: np.ndarray,
                     desired_px: tuple[float, float], true_px: Sequence[np.ndarray],
                     matched_px: Sequence[np.ndarray] | None = None, scores: Sequence[float] | None = None,
                     relocalised: Sequence[bool] | None = None, title: str = "") -> Path:
    """One row: the template, then wrist frames with the desired point (+), the true target
    centre (o) and, when given, the matcher's peak (x) with its NCC score; a peak that
    relocalisation put there (``relocalised``) is drawn in cyan and its frame titled "reloc."."""
    n = len(frames) + 1
    fig, axes = plt.subplots(1, n, figsize=(2.3 * n, 2.6))
    axes[0].imshow(template, interpolation="nearest")
    axes[0].set_title("template", fontsize=9)
    for k, ax in enumerate(axes[1:]):
        ax.imshow(frames[k])
        ax.plot(*desired_px, "+", color="lime", ms=14, mew=2)
        ax.plot(*true_px[k], "o", mfc="none", mec="red", ms=10, mew=1.5)
        label = f"step {steps[k]}"
        if matched_px is not None:
            moved = relocalised is not None and relocalised[k]
            ax.plot(*matched_px[k], "x", color="cyan" if moved else "yellow", ms=10, mew=2)
            if scores is not None:
                label += f"  $\\gamma$={scores[k]:.2f}"
            label += "  reloc." if moved else ""
        ax.set_title(label, fontsize=9)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    legend = "+ desired   o true target" + ("   x match" if matched_px is not None else "")
    legend += "   cyan x: relocalised" if relocalised is not None and any(relocalised) else ""
    fig.suptitle(f"{title}    {legend}" if title else legend, fontsize=9)
    return _saved(fig, path)


def save_registration_views(path: Path, views: Sequence[tuple[str, "RegistrationCurve", float | None]],
                            title: str = "") -> Path:
    """One row per view (label, ``goal_registration.RegistrationCurve``, true log sigma or None): the
    wrist window about the match, the goal window at sigma = 1, the goal window resampled by the
    best sigma on the grid (what the registration says the wrist window is), and NCC against log sigma
    with the best grid sigma (dot) and the truth (dashed). Windows are grey and downsampled."""
    fig, axes = plt.subplots(len(views), 4, figsize=(10, 2.6 * len(views)), squeeze=False)
    for row, (label, curve, truth) in zip(axes, views):
        unit = int(np.argmin(np.abs(curve.log_scales)))
        best = curve.best
        panels = [(curve.wrist_window, f"{label}: wrist window"), (curve.goal_windows[unit], "goal window, sigma = 1"),
                  (curve.goal_windows[best], f"goal window, sigma = {np.exp(curve.log_scales[best]):.3f}")]
        for ax, (window, name) in zip(row, panels):
            ax.imshow(window, cmap="gray", interpolation="nearest")
            ax.set_title(name, fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
        ax = row[3]
        ax.plot(curve.log_scales, curve.scores, ".-")
        ax.plot(curve.log_scales[best], curve.scores[best], "o", color="tab:orange", label="best on the grid")
        if truth is not None:
            ax.axvline(truth, color="k", ls="--", lw=1, label=f"truth {truth:+.3f}")
        ax.set_xlabel("log sigma", fontsize=8)
        ax.set_ylabel("NCC", fontsize=8)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9)
    return _saved(fig, path)


HALF_SPANS = {"whole": (0, 1, 0, 1), "top": (0, 0.5, 0, 1), "bottom": (0.5, 1, 0, 1), "left": (0, 1, 0, 0.5),
              "right": (0, 1, 0.5, 1)}
"""Each ``hierarchical.PART_NAMES`` part as fractions (top, bottom, left, right) of the template's box."""


def save_match_explanations(path: Path, rows: Sequence[dict], title: str = "") -> Path:
    """One row per match explained (an NCC matcher's ``explain``). Each row is a dict with
    ``goal_image``, ``template_box`` (x, y, w, h px in it), ``image``, ``explanation`` and optionally
    ``target_mask`` (bool (H, W)), ``true_px`` (the target's centre (x, y), circled in red) and ``label``.
    Left: the goal picture, the template's box in yellow and the look-alikes cut out in red, each with its
    fused NCC at the match. Right: the image, the matched box (the template's size times sigma) with the
    part that scored it on the finest tap shaded, the target's outline in yellow; the title gives the
    best first-grid score near the match and, where the explanation has it, near the true target
    (``MatchExplanation``), and lists each tap's NCC at the match and, for halves, the part that scored it."""
    from matplotlib.patches import Rectangle

    fig, axes = plt.subplots(len(rows), 2, figsize=(7.2, 3.3 * len(rows)), squeeze=False)
    for (goal_ax, image_ax), row in zip(axes, rows):
        explanation = row["explanation"]
        bx, by, bw, bh = row["template_box"]
        goal_ax.imshow(row["goal_image"])
        goal_ax.add_patch(Rectangle((bx, by), bw, bh, fill=False, ec="yellow", lw=1.5))
        for k, ((x, y, w, h), score) in enumerate(zip(explanation.look_alike_boxes, explanation.look_alike_scores)):
            goal_ax.add_patch(Rectangle((x, y), w, h, fill=False, ec="red", lw=1.2))
            goal_ax.text(x, y - 1, f"{k + 1}: {score:.2f}", color="white", fontsize=6, va="bottom",
                         bbox=dict(fc="red", alpha=0.7, pad=0.5, lw=0))
        goal_ax.set_title("goal picture: template (yellow), look-alikes cut out (red)\nwith their fused NCC at the match"
                          if explanation.look_alike_boxes else "goal picture: template (yellow)", fontsize=7)
        image = row["image"]
        image_ax.imshow(image, extent=(0, image.shape[1], image.shape[0], 0))
        if row.get("target_mask") is not None:
            height, width = row["target_mask"].shape
            image_ax.contour(np.arange(width) + 0.5, np.arange(height) + 0.5, row["target_mask"], levels=[0.5],
                             colors="yellow", linewidths=0.6)
        if row.get("true_px") is not None:
            image_ax.plot(*row["true_px"], "o", mfc="none", mec="red", ms=10, mew=1.5)
        x, y, score, sigma = explanation.match
        w, h = bw * sigma, bh * sigma
        left, top = x - w / 2, y - h / 2
        image_ax.add_patch(Rectangle((left, top), w, h, fill=False, ec="cyan", lw=1.5))
        best = explanation.best_parts()
        finest = next(iter(best.values()))
        t0, t1, l0, l1 = HALF_SPANS[finest]
        image_ax.add_patch(Rectangle((left + l0 * w, top + t0 * h), (l1 - l0) * w, (t1 - t0) * h, color="cyan",
                                     alpha=0.3, lw=0))
        taps = ", ".join(f"{tap}: {'' if part == 'whole' else part + ' '}{max(explanation.part_scores[tap]):.2f}"
                         for tap, part in best.items())
        target = explanation.target_score
        target = "" if target is None else f", target {target:.2f}" if np.isfinite(target) else ", target off the grid"
        grid = {None: "first grid", True: "escalated grid", False: "whole-template grid"}[explanation.escalated]
        image_ax.set_title(f"{row.get('label', '')}\nmatch {score:.2f} (sigma {sigma:.2f}); {grid}: here "
                           f"{explanation.first_grid_score:.2f}{target}\n"
                           f"NCC per tap: {taps}", fontsize=7)
        image_ax.set_xlim(0, image.shape[1])
        image_ax.set_ylim(image.shape[0], 0)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=8)
    return _saved(fig, path, dpi=90, top_in=0.25 if title else 0.0)


def pick_frames(num_frames: int, count: int = 6, include: Sequence[int] = ()) -> list[int]:
    """``count`` indices spread evenly over an episode of ``num_frames`` frames (first and last
    included), plus those in ``include``."""
    spread = np.linspace(0, num_frames - 1, min(count, num_frames)).round().astype(int).tolist()
    return sorted(set(spread) | set(include))


def save_training_plots(out: Path, episodes: list[dict], evals: list[dict], title: str = "") -> list[Path]:
    """Fig. 4 of the paper for one run, plus evaluation success: ``return_vs_episodes.png``
    (training return per online episode, with a 10-episode moving mean), ``alpha_loss_vs_episodes.png``
    (mean entropy-coefficient loss per episode) and ``success_vs_episodes.png`` (held-out success
    rate vs online episodes)."""
    out = Path(out)
    paths = []

    def figure(name: str, ylabel: str, draw):
        fig, ax = plt.subplots(figsize=(5, 3.2))
        draw(ax)
        ax.set_xlabel("online episodes")
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        paths.append(_saved(fig, out / name))

    if episodes:
        x = np.array([e["episode"] for e in episodes])
        returns = np.array([e["return"] for e in episodes])
        window = min(10, len(returns))
        smooth = np.convolve(returns, np.ones(window) / window, mode="valid")

        def draw_return(ax):
            ax.plot(x, returns, ".", alpha=0.4, label="episode")
            ax.plot(x[window - 1:], smooth, "-", label=f"mean of {window}")
            ax.legend(fontsize=8)

        figure("return_vs_episodes.png", "return", draw_return)
        alpha = [(e["episode"], e["alpha_loss"]) for e in episodes if e.get("alpha_loss") is not None]

        def draw_alpha(ax):
            if alpha:
                ax.plot(*zip(*alpha), "-")
            else:
                ax.text(0.5, 0.5, "no temperature update yet (actor warm-up)", ha="center", transform=ax.transAxes)

        figure("alpha_loss_vs_episodes.png", "entropy coefficient loss", draw_alpha)
    if evals:
        figure("success_vs_episodes.png", "held-out success rate",
               lambda ax: (ax.plot([e["online_episodes"] for e in evals], [e["success_rate"] for e in evals], "o-"),
                           ax.set_ylim(-0.02, 1.02)))
    return paths


def save_psi_plot(path: Path, rows_by_controller: dict[str, list[dict]], title: str = "") -> Path:
    """Success rate (with its 95 % interval) and median steps to threshold against |psi| (deg), one
    line per controller, from ``pipeline.evaluation.by_psi`` rows."""
    fig, (ax_success, ax_steps) = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, rows in rows_by_controller.items():
        rows = [r for r in rows if r["episodes"]]
        centre = [(r["psi_low"] + r["psi_high"]) / 2 for r in rows]
        rate = np.array([r["success_rate"] for r in rows])
        low = rate - np.array([r["success_interval"][0] for r in rows])
        high = np.array([r["success_interval"][1] for r in rows]) - rate
        line = ax_success.errorbar(centre, rate, yerr=[low, high], marker="o", capsize=3, label=name)
        steps = [np.nan if r["median_steps_to_threshold"] is None else r["median_steps_to_threshold"] for r in rows]
        ax_steps.plot(centre, steps, marker="o", color=line[0].get_color(), label=name)
    ax_success.set_ylim(-0.03, 1.03)
    ax_success.set_ylabel("success rate (95 % Wilson interval)")
    ax_steps.set_ylabel("median steps to threshold")
    for ax in (ax_success, ax_steps):
        ax.set_xlabel("|psi| (deg), 30 deg bins")
        ax.set_xlim(0, 180)
        ax.set_xticks(np.arange(0, 181, 30))
        ax.grid(alpha=0.3)
    ax_success.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return _saved(fig, path, dpi=120)


def save_action_trace(path: Path, actions: np.ndarray, reference: np.ndarray, px_errors: np.ndarray,
                      threshold_px: float, title: str = "") -> Path:
    """One episode, step by step: per action axis the policy's action a(t) against the IBVS law's
    action on the same matcher state (``reference``), and below the true error ||e|| (px, log axis)
    with the success threshold. A policy that repeats its last action (the copycat of cloning from
    histories) holds its line while the law's turns.

    actions, reference: (T, A) in [-1, 1] (x, y[, z] of the camera's velocity command);
    px_errors: (T,) after each step."""
    steps = np.arange(len(actions))
    axis_names = ("x", "y", "z")[:actions.shape[1]]
    fig, axes = plt.subplots(len(axis_names) + 1, 1, figsize=(7, 1.7 * (len(axis_names) + 1) + 0.6), sharex=True)
    for k, (ax, name) in enumerate(zip(axes, axis_names)):
        ax.plot(steps, actions[:, k], color="C0", label="policy a(t)")
        ax.plot(steps, reference[:, k], "--", color="C1", label="IBVS law on the same state")
        ax.axhline(0, color="grey", lw=0.6)
        ax.set_ylim(-1.08, 1.08)
        ax.set_ylabel(f"a_{name}")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].semilogy(steps, np.maximum(px_errors, 1e-2), color="C3")
    axes[-1].axhline(threshold_px, ls=":", color="grey", label=f"threshold {threshold_px:.1f} px")
    axes[-1].set_ylabel("||e|| (px)")
    axes[-1].set_xlabel("step (10 Hz)")
    axes[-1].legend(fontsize=8, loc="upper right")
    axes[-1].grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    return _saved(fig, path)
