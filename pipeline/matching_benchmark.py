"""Template-matching benchmark on servo scenes (the protocol of the paper's Table 1).

Frames: for each seed, reset ``UR5eVisualServo-v1`` (random layout and lighting), drive the
camera from home with one random velocity held for 0-``MAX_RANDOM_STEPS`` steps (a random pose),
and keep the frame only if every object's segmentation id is visible. Template = the episode's
``template`` (template phase, nominal light), the centre crop of its ``goal_image`` (kept for the
matchers that use the template's picture, ``TemplateMatcher.uses_context``); map image = the
servo-phase wrist image.
Ground truth = the largest 8-connected component of the target's segmentation mask; a match is a
hit when the predicted point lies inside that component; the pixel error is measured to its
centroid. Every method sees the same frames; time per match is one image at batch 1 with the
template prepared beforehand and a first match already made (the paper excludes initialisation
too; a servo loop matches every step against the same template, and the fused matcher keeps the template's
FFTs per image size from its first match on).
"""

import json
import time
from dataclasses import dataclass, fields
from typing import Any
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

import tasks
from pipeline.perception import DeepNCCMatcher, TemplateMatcher
from pipeline.perception.base import TemplateContext
from pipeline.perception.explanation import example_rows
from pipeline.rollout import run_episode
from pipeline.servo_state import goal_contexts
from pipeline.stats import wilson_interval
from pipeline.viz import save_match_explanations

MAX_RANDOM_STEPS = 10
THROUGHPUT_BATCH = 32


@dataclass
class Frames:
    """Benchmark frames, stacked over N scenes (pixel coordinates as in ``base``)."""
    seeds: np.ndarray  # (N,) reset seed
    images: np.ndarray  # (N, H, W, 3) uint8 servo-phase wrist images
    templates: np.ndarray  # (N, 32, 32, 3) uint8
    target_masks: np.ndarray  # (N, H, W) bool, the target's largest connected component
    centroids: np.ndarray  # (N, 2) float (x, y) px of that component
    light_params: np.ndarray  # (N, 4) azimuth, elevation (rad), brightness, diffuse coefficient
    object_kinds: np.ndarray  # (N, 1 + distractors) index into tasks.visual_servo.OBJECT_KINDS, target first
    object_colours: np.ndarray  # (N, 1 + distractors, 3) RGB in [0, 1], target first
    goal_images: np.ndarray | None = None  # (N, H, W, 3) uint8 template-phase wrist images; None: not kept

    def save(self, path: Path) -> None:
        np.savez_compressed(path, **{f.name: getattr(self, f.name) for f in fields(self)
                                     if getattr(self, f.name) is not None})

    @classmethod
    def load(cls, path: Path) -> "Frames":
        """Frames saved by ``save``; files written before ``goal_images`` was kept load without them."""
        with np.load(path) as data:
            return cls(**{f.name: data[f.name] for f in fields(cls) if f.name in data.files})

    def template_contexts(self, frames: slice = slice(None)) -> TemplateContext:
        """The ``frames``' templates' pictures (their goal images) and boxes there (the centre crop),
        for ``TemplateMatcher.prepare_in_context``."""
        if self.goal_images is None:
            raise ValueError("these frames were saved without their goal images (before they were kept); "
                             "delete the frames file and run again to render it with them")
        return goal_contexts(torch.from_numpy(self.goal_images[frames]))

    def prepared_templates(self, matcher: TemplateMatcher, frames: slice) -> Any:
        """The ``frames``' templates prepared by ``matcher``, in their goal images if it uses them."""
        templates = torch.from_numpy(self.templates[frames])
        if matcher.uses_context:
            return matcher.prepare_in_context(templates, self.template_contexts(frames))
        return matcher.prepare(templates)

    def __len__(self) -> int:
        return len(self.seeds)


SIMILAR_COLOUR_DISTANCE = 0.2
"""Distractors whose RGB colour (in [0, 1]^3) is closer than this to the target's count as same-coloured."""


def target_component(segmentation: np.ndarray, target_id: int) -> np.ndarray:
    """(H, W) bool mask of the largest 8-connected component of pixels with ``target_id``."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats((segmentation == target_id).astype(np.uint8), 8)
    if count < 2:
        return np.zeros(segmentation.shape, dtype=bool)
    return labels == 1 + np.argmax(stats[1:, cv2.CC_STAT_AREA])


def render_frames(n_scenes: int, num_distractors: int, first_seed: int = 0,
                  same_colour_prob: float = 0.0, **task_kwargs) -> tuple[Frames, int]:
    """Render ``n_scenes`` valid frames (see module docstring); also returns how many were rejected.
    ``task_kwargs`` go to ``gym.make`` (e.g. ``variant="realistic"``)."""
    env = gym.make(tasks.ENV_ID, num_distractors=num_distractors, same_colour_prob=same_colour_prob,
                   obs_mode="rgb+segmentation", **task_kwargs)
    rows, rejected, seed = [], 0, first_seed
    with tqdm(total=n_scenes, desc="render scenes", unit="scene") as bar:
        while len(rows) < n_scenes:
            row = _render_one(env, seed)
            seed += 1
            if row is None:
                rejected += 1
                continue
            rows.append(row)
            bar.update()
    env.close()
    return Frames(*(np.stack(column) for column in zip(*rows))), rejected


def _render_one(env, seed: int):
    rng = np.random.default_rng(seed)
    action = torch.as_tensor(rng.uniform(-1, 1, (1, *env.unwrapped.single_action_space.shape)), dtype=torch.float32)
    num_steps = int(rng.integers(0, MAX_RANDOM_STEPS + 1))
    if num_steps == 0:
        obs, _ = env.reset(seed=seed)
    else:
        ended = []
        episode = run_episode(env, lambda obs: action, seed, max_steps=num_steps, keep_final_obs=True,
                              on_step=lambda step: ended.append(step.done))
        if ended[-1]:
            return None
        obs = episode.final_obs
    segmentation = obs["sensor_data"]["wrist"]["segmentation"][0, ..., 0].cpu().numpy().copy()
    object_ids = [int(obj.per_scene_id[0]) for obj in env.unwrapped.objects]
    if not np.isin(object_ids, segmentation).all():
        return None
    mask = target_component(segmentation, int(obs["extra"]["target_seg_id"][0]))
    rows, cols = np.nonzero(mask)
    extra = {k: v[0].cpu().numpy().copy() for k, v in obs["extra"].items()}  # copies: the env reuses its buffers
    return (np.int64(seed), obs["sensor_data"]["wrist"]["rgb"][0].cpu().numpy().copy(), extra["template"], mask,
            np.array([cols.mean() + 0.5, rows.mean() + 0.5]), extra["light_params"], extra["object_kinds"],
            extra["object_colours"], extra["goal_image"])


def zoom_frames(frames: Frames, low: float, high: float, seed: int = 0) -> tuple[Frames, np.ndarray]:
    """Zoom each servo image (and its target mask and centroid) about the image centre by a factor
    drawn uniformly from [low, high] (seeded): a synthetic change of camera height, the template
    keeping its scale. Zooming out fills the border by replicating the edge. Returns the frames and
    the (N,) factors (the target's true scale relative to the template, up to perspective)."""
    factors = np.random.default_rng(seed).uniform(low, high, len(frames))
    height, width = frames.images.shape[1:3]
    centre = np.array([width / 2, height / 2])
    images, masks = [], []
    for image, mask, factor in zip(frames.images, frames.target_masks, factors):
        # pixel (x, y) in our convention = OpenCV's (x - 0.5, y - 0.5); x' = factor * (x - c) + c
        warp = np.array([[factor, 0, (1 - factor) * (centre[0] - 0.5)], [0, factor, (1 - factor) * (centre[1] - 0.5)]])
        images.append(cv2.warpAffine(image, warp, (width, height), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE))
        masks.append(cv2.warpAffine(mask.astype(np.uint8), warp, (width, height), flags=cv2.INTER_NEAREST) > 0)
    zoomed = dict(vars(frames), images=np.stack(images), target_masks=np.stack(masks),
                  centroids=(frames.centroids - centre) * factors[:, None] + centre)
    return Frames(**zoomed), factors


def run_method(matcher: TemplateMatcher, frames: Frames) -> dict:
    """Predictions (N, 3), per-frame time (s), for matchers that estimate it the scale (N,) and, for a
    cascade (``HierarchicalNCCMatcher.stands``), whether the whole template's pass decided (N,) bool, of
    one matcher, one frame at a time (the gate's pass is run again after the timed match)."""
    predictions, seconds, stood = [], [], []
    cascade = getattr(matcher, "cascade", None) is not None
    match = matcher.match_with_scale if matcher.estimates_scale else matcher.match_batch
    for index, image in enumerate(tqdm(frames.images, desc=matcher.name, unit="match", leave=False)):
        prepared = frames.prepared_templates(matcher, slice(index, index + 1))
        image = torch.from_numpy(image)[None]
        match(image, prepared)  # an episode's first match: fills caches kept per image size (template FFTs)
        start = time.perf_counter()
        predictions.append(match(image, prepared)[0].numpy())
        seconds.append(time.perf_counter() - start)
        if cascade:
            stood.append(bool(matcher.stands(image, prepared)[0]))
    predictions = np.stack(predictions)
    return dict(predictions=predictions[:, :3], seconds=np.array(seconds),
                scales=predictions[:, 3] if matcher.estimates_scale else None,
                stood=np.array(stood) if cascade else None)


def batched_ms_per_image(matcher: DeepNCCMatcher, frames: Frames, batch: int = THROUGHPUT_BATCH) -> float:
    """Mean ms per image when ``batch`` frames (each with its own template) are matched in one call."""
    images = torch.from_numpy(frames.images[:batch])
    prepared = frames.prepared_templates(matcher, slice(batch))
    matcher.match_batch(images, prepared)  # warm-up
    start = time.perf_counter()
    matcher.match_batch(images, prepared)
    return (time.perf_counter() - start) * 1e3 / len(images)


def hits_of(predictions: np.ndarray, frames: Frames) -> np.ndarray:
    """(N,) bool: the predicted point lies inside the target's component."""
    x, y = predictions[:, 0], predictions[:, 1]
    height, width = frames.target_masks.shape[1:]
    found = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (y >= 0) & (x < width) & (y < height)
    cols, rows = np.where(found, x, 0).astype(int), np.where(found, y, 0).astype(int)
    return found & frames.target_masks[np.arange(len(x)), rows, cols]


def subsets(frames: Frames, zoom: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Named boolean frame subsets for the breakdown: lighting extremes, the target's visible area
    (px^2: small = seen from high up or occluded), look-alike distractors and, for zoomed frames
    (``zoom_frames``), the zoom's lowest and highest quartile."""
    brightness, diffuse = frames.light_params[:, 2], frames.light_params[:, 3]
    area = frames.target_masks.reshape(len(frames), -1).sum(1)
    colour_distance = np.linalg.norm(frames.object_colours[:, 1:] - frames.object_colours[:, :1], axis=-1)
    same_colour = colour_distance < SIMILAR_COLOUR_DISTANCE  # (N, distractors)
    same_kind = frames.object_kinds[:, 1:] == frames.object_kinds[:, :1]
    by_zoom = {} if zoom is None else {"zoom_lowest_quartile": zoom <= np.quantile(zoom, 0.25),
                                       "zoom_highest_quartile": zoom >= np.quantile(zoom, 0.75)}
    return {
        "all": np.ones(len(frames), dtype=bool), **by_zoom,
        "brightness_lowest_quartile": brightness <= np.quantile(brightness, 0.25),
        "brightness_highest_quartile": brightness >= np.quantile(brightness, 0.75),
        "diffuse_lowest_quartile": diffuse <= np.quantile(diffuse, 0.25),
        "diffuse_highest_quartile": diffuse >= np.quantile(diffuse, 0.75),
        "target_area_lowest_quartile": area <= np.quantile(area, 0.25),
        "target_area_highest_quartile": area >= np.quantile(area, 0.75),
        "distractor_same_colour": same_colour.any(1),
        "distractor_same_kind": same_kind.any(1),
        "distractor_same_colour_and_kind": (same_colour & same_kind).any(1),
        "no_distractor_of_same_colour_or_kind": ~(same_colour | same_kind).any(1),
    }


def summarise(result: dict, frames: Frames, zoom: np.ndarray | None = None) -> dict:
    """Match rate (+ Wilson 95 %), pixel error to the centroid, timing, the subset breakdown, for
    zoomed frames and a scale-estimating matcher the median |log(estimated scale / zoom)| on hits and, for a
    cascade, the share of frames whose whole-template match stood and the match rate and median ms of
    those (``stood``) and of the escalated ones."""
    hits = hits_of(result["predictions"], frames)
    error = np.linalg.norm(result["predictions"][:, :2] - frames.centroids, axis=1)
    found = np.isfinite(error)
    ms = result["seconds"] * 1e3
    breakdown = {}
    for name, subset in subsets(frames, zoom).items():
        n, k = int(subset.sum()), int(hits[subset].sum())
        breakdown[name] = dict(n=n, match_rate=k / max(n, 1), wilson95=wilson_interval(k, n))
    scale_error = {}
    if result.get("scales") is not None and zoom is not None and hits.any():
        scale_error["log_scale_error_median_hits"] = float(np.median(np.abs(np.log(result["scales"] / zoom))[hits]))
    cascade = {}
    if result.get("stood") is not None:
        cascade["stood_share"] = float(result["stood"].mean())
        for name, part in (("stood", result["stood"]), ("escalated", ~result["stood"])):
            cascade[name] = dict(n=int(part.sum()), match_rate=float(hits[part].mean()) if part.any() else None,
                                 ms_per_match=float(np.median(ms[part])) if part.any() else None)
    return dict(
        **scale_error, **cascade, match_rate=float(hits.mean()), wilson95=wilson_interval(int(hits.sum()), len(hits)),
        lost_rate=float(1 - found.mean()),
        px_error_median=float(np.median(error[found])) if found.any() else None,
        px_error_p95=float(np.percentile(error[found], 95)) if found.any() else None,
        px_error_median_hits=float(np.median(error[hits])) if hits.any() else None,
        ms_per_match=float(np.median(ms)), ms_per_match_mean=float(ms.mean()),
        ms_per_match_p95=float(np.percentile(ms, 95)),
        breakdown=breakdown)


NEAR_TIE = 0.1
"""A miss whose target's place scored within this below the match's place on the first grid is a near tie
(``miss_causes``). On the realistic 500 frames the scale preset's misses split around it: margins' quartiles 0.006 /
0.051 / 0.124 (docs/design.md, "The true target's score")."""
MISS_CAUSES = ("target_off_grid", "verification_moved", "near_tie", "clear")
"""``miss_causes``' bins, in its docstring's order."""


def miss_causes(matcher, frames: Frames, predictions: np.ndarray) -> dict:
    """The misses of ``predictions`` ((N, 3) x, y, score px) of a matcher with ``explain``, sorted by how its
    first grid scored the target's place (the target mask's centroid) against the match's place
    (``MatchExplanation.first_grid_score``, ``target_score``): ``target_off_grid``, no template fits there (the
    image border); ``verification_moved``, the target's place scored higher, so the verification moved the
    match off it; ``near_tie``, it scored less than ``NEAR_TIE`` below (a look-alike of nearly the target's
    score, or a peak next to the target but off its mask); ``clear``, further below (a hidden or relit target
    that barely registers). Also ``margin_median``, the match's place's score less the target's over the
    misses that have both (None without)."""
    hits = hits_of(predictions, frames)
    counts, margins = dict.fromkeys(MISS_CAUSES, 0), []
    for index in tqdm(np.flatnonzero(~hits), desc=f"scoring {matcher.name}'s misses", unit="frame", leave=False):
        window = slice(index, index + 1)
        explanation = matcher.explain(torch.from_numpy(frames.images[index])[None],
                                      frames.prepared_templates(matcher, window),
                                      target_px=tuple(frames.centroids[index].tolist()))
        if not np.isfinite(explanation.target_score):
            counts["target_off_grid"] += 1
            continue
        margin = explanation.first_grid_score - explanation.target_score
        margins.append(margin)
        counts["verification_moved" if margin < 0 else "near_tie" if margin < NEAR_TIE else "clear"] += 1
    return dict(counts, margin_median=float(np.median(margins)) if margins else None)


def miss_causes_table(summaries: dict[str, dict]) -> str:
    """The ``miss_causes`` of the methods that have them, as markdown (empty if none)."""
    scored = {name: s["miss_causes"] for name, s in summaries.items() if "miss_causes" in s}
    if not scored:
        return ""
    lines = ["", f"Misses by the first grid's score at the target's place against the match's (near tie: within "
                 f"{NEAR_TIE}):", "", "| method | " + " | ".join(MISS_CAUSES) + " | margin median |",
             "|---|" + "---|" * (len(MISS_CAUSES) + 1)]
    for name, causes in scored.items():
        margin = "-" if causes["margin_median"] is None else f"{causes['margin_median']:.3f}"
        lines.append(f"| {name} | " + " | ".join(str(causes[c]) for c in MISS_CAUSES) + f" | {margin} |")
    return "\n".join(lines) + "\n"


def markdown_table(summaries: dict[str, dict]) -> str:
    """The Table 1 analogue plus the breakdown, as markdown."""
    lines = ["| method | match rate (%) | 95% Wilson | lost (%) | px error median / p95 | ms/match median / mean / p95 |",
             "|---|---|---|---|---|---|"]
    for name, s in summaries.items():
        low, high = s["wilson95"]
        err = "-" if s["px_error_median"] is None else f"{s['px_error_median']:.1f} / {s['px_error_p95']:.1f}"
        lines.append(f"| {name} | {100 * s['match_rate']:.1f} | {100 * low:.1f}-{100 * high:.1f} | "
                     f"{100 * s['lost_rate']:.1f} | {err} | {s['ms_per_match']:.1f} / {s['ms_per_match_mean']:.1f} / "
                     f"{s['ms_per_match_p95']:.1f} |")
    subset_names = list(next(iter(summaries.values()))["breakdown"])
    lines += ["", "Match rate (%) by subset (n frames):", "",
              "| subset | n | " + " | ".join(summaries) + " |", "|---|---|" + "---|" * len(summaries)]
    for subset in subset_names:
        n = next(iter(summaries.values()))["breakdown"][subset]["n"]
        rates = " | ".join(f"{100 * s['breakdown'][subset]['match_rate']:.1f}" for s in summaries.values())
        lines.append(f"| {subset} | {n} | {rates} |")
    for name, s in summaries.items():
        if "stood_share" in s:
            stood, escalated = s["stood"], s["escalated"]
            lines += ["", f"{name}: the whole template's pass decided {stood['n']} frames "
                          f"({100 * s['stood_share']:.1f} %){_rate_and_ms(stood)}; {escalated['n']} escalated"
                          f"{_rate_and_ms(escalated)}."]
    return "\n".join(lines) + "\n" + miss_causes_table(summaries)


def _rate_and_ms(part: dict) -> str:
    """", match rate R %, median M ms" of a cascade's stood or escalated frames (``summarise``), "" for none."""
    return "" if not part["n"] else f", match rate {100 * part['match_rate']:.1f} %, median {part['ms_per_match']:.1f} ms"


def explained_grid(matcher, frames: Frames, predictions: np.ndarray, path: Path, n_rows: int = 6) -> None:
    """PNG of an NCC matcher's ``explain`` on up to half misses, the rest hits of ``predictions``
    ((N, 3) x, y, score px): per frame, the look-alikes cut out of the goal picture, the part of the
    template that scored the match and the best score near the target's centroid
    (``viz.save_match_explanations``)."""

    hits = hits_of(predictions, frames)
    rows = []
    for index in tqdm(example_rows(hits, n_rows), desc=f"explaining {matcher.name}", unit="frame", leave=False):
        window = slice(index, index + 1)
        context = frames.template_contexts(window) if frames.goal_images is not None else None
        explanation = matcher.explain(torch.from_numpy(frames.images[index])[None],
                                      frames.prepared_templates(matcher, window),
                                      target_px=tuple(frames.centroids[index].tolist()))
        rows.append(dict(goal_image=frames.goal_images[index] if context is not None else frames.templates[index],
                         template_box=context.boxes[0].tolist() if context is not None else
                         (0, 0, *frames.templates.shape[2:0:-1]),
                         image=frames.images[index], explanation=explanation, target_mask=frames.target_masks[index],
                         label=f"seed {frames.seeds[index]}: {'hit' if hits[index] else 'miss'},"))
    save_match_explanations(path, rows, title=matcher.name)


def example_grid(frames: Frames, predictions: dict[str, np.ndarray], path: Path, n_rows: int = 8) -> None:
    """PNG grid like the paper's Fig. 3: template, then each method's image with its match marked
    (green circle = hit, red cross = miss; the target's outline in yellow). Rows: up to half of
    them the first method's misses, the rest its hits."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(predictions)
    hits = {name: hits_of(p, frames) for name, p in predictions.items()}
    order = example_rows(hits[names[0]], n_rows)
    height, width = frames.images.shape[1:3]
    figure, axes = plt.subplots(len(order), 1 + len(names), figsize=(2.2 * (1 + len(names)), 2.2 * len(order)),
                                squeeze=False)
    for row, index in enumerate(order):
        axes[row, 0].imshow(frames.templates[index])
        axes[row, 0].set_title(f"template (seed {frames.seeds[index]})", fontsize=7)
        for column, name in enumerate(names, start=1):
            ax = axes[row, column]
            ax.imshow(frames.images[index], extent=(0, width, height, 0))
            ax.contour(np.arange(width) + 0.5, np.arange(height) + 0.5, frames.target_masks[index], levels=[0.5],
                       colors="yellow", linewidths=0.6)
            x, y, score = predictions[name][index]
            hit = hits[name][index]
            if np.isfinite(x):
                ax.plot(x, y, "o" if hit else "x", ms=8, mfc="none", mec="lime" if hit else "red", mew=1.5)
            ax.set_xlim(0, width)
            ax.set_ylim(height, 0)
            ax.set_title(f"{name}: {'hit' if hit else 'miss'} ({score:.2f})", fontsize=7)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    figure.tight_layout()
    figure.savefig(path, dpi=80)
    plt.close(figure)


def write_json(path: Path, payload: dict) -> None:
    path.write_text(json.dumps(payload, indent=2, default=lambda o: o.item() if hasattr(o, "item") else str(o)))
