"""Paper Table 1 on our scenes: match rate and time per match of SIFT, ORB, pixel NCC and CNN NCC.

    python scripts/benchmark_matching.py --scenes 500 --out outputs/matching
    python scripts/benchmark_matching.py --zoom 0.7 1.4          # images zoomed about their centre
    python scripts/benchmark_matching.py --variant realistic     # the task's realistic scenes, their matchers
    python scripts/benchmark_matching.py --pairs ../shared/data/KTMdata   # real image pairs
    python scripts/benchmark_matching.py --methods pixel_ncc scale --scales 1.0 --no-verify   # one scale, unverified

``--methods`` takes matcher presets (``perception.config.PRESETS``; default: the variant's
``BENCHMARK_METHODS``, which hold its recipe's matcher); ``--backbone``, ``--scales``, ``--tap-weights``,
``--parts`` and ``--no-verify`` change those fields of every deep preset run (results keep the preset's
name and record the configuration that ran).

Scenes: writes results.json, table.md, examples.png, config.json and, per CNN method,
explained_NAME.png (the look-alikes cut out of each goal picture, the part of the template that scored
the match and the best score near the target, on misses and hits) into --out; results.json and table.md
also sort each CNN method's misses by how its first grid scored the target's place against the match's
(``matching_benchmark.miss_causes``) and, for a cascade (``robust_cascade``), count the frames its whole template's pass
decided and those it escalated, with each part's match rate and median ms (see
``pipeline.matching_benchmark`` for the protocol); the last line printed is one JSON object
{"methods": {NAME: {"match_rate": ..., "ms_per_match": ... (median), "ms_per_match_mean": ...}}, "host": ...}.
Real pairs (``--pairs``, see ``pipeline.perception.real_pairs``): writes results.json, success.png,
config.json and, per CNN method, explained_NAME.png (misses at IoU 0.5 first); prints the
success AUC over IoU thresholds 0, 0.05, ..., 1, the centre-in-box rate and ms per match per method,
last line {"methods": {NAME: {"auc": ..., "hit_rate": ..., "ms_per_match": ...}}, "host": ...}.

Times depend on what else the host runs (the same match took 17-28 ms within one hour here): each
method also gets ``ms_vs_pixel_ncc``, its median over pixel NCC's in the same run, when pixel_ncc is
among the methods, and ``host`` records the OpenMP wait policy, the threads, the 1-minute load
average at the start and the end, and the run's peak resident memory (GB).
"""

import os

# Idle OpenMP threads sleep instead of spinning: on a machine shared with the renderer or other
# jobs, spinning threads steal the cores they wait for (2-thread matches measured 6x slower).
import _runtime_env  # noqa: E402  (before torch)

import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Literal  # noqa: E402

import cv2  # noqa: E402
import torch  # noqa: E402

from pipeline.matching_benchmark import (Frames, batched_ms_per_image, example_grid, explained_grid,  # noqa: E402
                                         markdown_table, miss_causes, render_frames, run_method, summarise,
                                         write_json, zoom_frames)
from pipeline.perception import HierarchicalNCCMatcher, TemplateMatcher, make_matcher  # noqa: E402
from pipeline.perception.config import PRESETS, MatcherConfig, MatcherPreset  # noqa: E402
from pipeline.perception.hierarchical import PART_VERIFICATIONS  # noqa: E402
from pipeline.perception.real_pairs import explained_pairs, load_pairs, run_on_pairs, success_plot  # noqa: E402
from pipeline.perception.weights import MissingWeightsError  # noqa: E402
from tasks import Variant  # noqa: E402


@dataclass
class MatchingArgs:
    scenes: int = 500
    """Number of valid frames rendered from the task."""
    distractors: int = 4
    """Distractor objects per scene."""
    same_colour_prob: float = 0.0
    """Probability that a distractor copies the target's colour (look-alike stress test)."""
    first_seed: int = 0
    """Seed of the first scene."""
    variant: Variant = "default"
    """Task variant passed to gym.make (design.md 'Task variants')."""
    zoom: tuple[float, float] | None = None
    """LOW HIGH: zoom each servo image about its centre by a factor drawn uniformly from [LOW, HIGH]
    (a synthetic camera-height change; the template keeps its scale)."""
    pairs: Path | None = None
    """Folder of real image pairs (KTM layout): run the real-pair benchmark instead of scenes."""
    methods: tuple[MatcherPreset, ...] | None = None
    """Matcher presets to compare (None: ``BENCHMARK_METHODS`` of the variant, or ``PAIR_METHODS`` with
    --pairs); CNN methods whose weights are missing are skipped with a note."""
    threads: int = 2
    """Torch and OpenCV threads."""
    device: str = "cpu"
    """Torch device of the CNN matchers."""
    backbone: str | None = None
    """Backbone of every deep method (default: theirs, mobilenet_v2; vgg16 needs its weights in torchvision's cache)."""
    scales: tuple[float, ...] | None = None
    """Template scales of the fused methods (default: theirs; 1.0 = no scale search)."""
    tap_weights: tuple[float, ...] | None = None
    """Fusion weight per tap of the fused methods, e.g. 1 2 0 (default: theirs); a weight of 0 leaves that
    tap out, and the backbone pass stops before it."""
    parts: Literal["whole", "halves"] | None = None
    """What the fused methods' taps correlate (default: theirs): the whole template or its best half."""
    verify: bool = True
    """Let the fused methods verify ambiguous peaks at twice the resolution, as they do by default;
    --no-verify matches once, on the first grid only."""
    frames: Path | None = None
    """npz cache of rendered frames: loaded if it exists (and has --scenes frames), else written."""
    examples: int = 8
    """Rows of the example grid."""
    out: Path = Path("outputs/matching")
    """Output directory."""
    verbose: bool = False
    """Let third-party warnings and logs through."""


def load_or_render(args) -> tuple[Frames, int | None]:
    if args.frames is not None and args.frames.exists():
        frames = Frames.load(args.frames)
        if len(frames) >= args.scenes:
            return frames, None
    frames, rejected = render_frames(args.scenes, args.distractors, args.first_seed, args.same_colour_prob,
                                     variant=args.variant)
    if args.frames is not None:
        frames.save(args.frames)
    return frames, rejected


SCENE_METHODS = ("sift", "orb", "pixel_ncc", "paper", "paper_verified")
CLUTTER_METHODS = ("pixel_ncc", "paper", "scale", "robust", "robust_cascade")
BENCHMARK_METHODS = {"default": SCENE_METHODS, "uncalibrated": SCENE_METHODS, "realistic": CLUTTER_METHODS,
                     "hard": CLUTTER_METHODS}
"""The presets compared on each variant's scenes by default: the baselines, the paper's matcher and
those the variant's recipe may use (``pipeline.recipes.RECIPES``)."""
PAIR_METHODS = ("pixel_ncc", "paper", "scale", "photo")
"""The presets compared on real image pairs by default."""


def configured(name: str, args) -> MatcherConfig:
    """Preset ``name`` with the command line's field overrides (``--backbone`` and ``--scales`` on deep
    presets; ``--tap-weights``, ``--parts`` and ``--no-verify`` on fused ones)."""
    config = PRESETS[name]
    if not config.is_deep:
        return config
    if args.backbone is not None:
        config = config.replace(backbone=args.backbone)
    if args.scales is not None:
        config = config.replace(scales=args.scales)
    if config.method != "fused":
        return config
    if args.tap_weights is not None:
        config = config.replace(tap_weights=args.tap_weights)
    if args.parts is not None:  # a verification then checks as many places as that part's default does
        config = config.replace(parts=args.parts, verification=config.verification and PART_VERIFICATIONS[args.parts])
    return config if args.verify else config.replace(verification=None)


def build_matcher(name: str, args, skipped: dict) -> TemplateMatcher | None:
    """Preset ``name`` as configured by the command line, or None (noted in ``skipped``) if its
    weights are missing; a configuration that cannot be made exits with the reason."""
    try:
        return make_matcher(configured(name, args), device=args.device if PRESETS[name].is_deep else "cpu")
    except MissingWeightsError as error:
        skipped[name] = str(error)
        print(f"skipping {name}: {error}", file=sys.stderr)
        return None
    except ValueError as error:  # e.g. --tap-weights of the wrong length
        sys.exit(f"benchmark_matching: {name}: {error}")


def host_record(config: dict) -> dict:
    """What makes ms from two runs incomparable: OpenMP's wait policy, threads, and the 1-minute load
    average when the run started and now (the same match took 17-28 ms in one hour here); and the run's
    peak resident memory, GB (KTM's smallest templates are enlarged 5x with their images: 12 GB with the
    halves' matchers)."""
    return dict(omp_wait_policy=config["omp_wait_policy"], threads=config["threads"],
                load_1min_start=config["load_1min"], load_1min_end=round(os.getloadavg()[0], 2),
                peak_rss_gb=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, 2))


def with_ratio_to_pixel_ncc(methods: dict) -> dict:
    """Adds ``ms_vs_pixel_ncc`` (median ms over pixel NCC's in the same run) where pixel NCC ran: the
    speed figure that survives a shared host."""
    base = methods.get("pixel_ncc", {}).get("ms_per_match", 0)
    if base <= 0:  # not run, or under 0.005 ms (rounded)
        return methods
    return {n: m | {"ms_vs_pixel_ncc": round(m["ms_per_match"] / base, 2)} for n, m in methods.items()}


def slow_on_pairs_note(matcher: TemplateMatcher) -> str | None:
    """What to expect before a scale-searching, verifying fused matcher runs on real photographs (up to
    1280 x 720 px: a median 2.2 s per KTM pair at 1 thread here; the halves 8-25 s), and the faster setting."""
    if not isinstance(matcher, HierarchicalNCCMatcher) or not matcher.estimates_scale or matcher.verification is None:
        return None
    cost = ("scores four halves of every template: on the KTM photographs that took 8-25 s per pair at 1 thread on "
            "a busy host (the 200 pairs 40 min to over an hour), and up to 12 GB of memory on the smallest templates, "
            "which are enlarged 5x with their images" if matcher.parts == "halves" else
            "on the KTM photographs that took a median 2.2 s per pair at 1 thread (the 200 pairs about 12 min)")
    return (f"note: {matcher.name} searches {len(matcher.scales)} scales and verifies ambiguous peaks, and {cost}; "
            "the photo preset (one scale, unverified) took 0.46 s for the whole template and scored higher there "
            "(docs/design.md, 'Real image pairs')")


def main_pairs(args, config: dict) -> None:
    """The real-pair benchmark (``--pairs``)."""
    pairs = load_pairs(args.pairs)
    results, methods, skipped = {}, {}, {}
    for name in args.methods:
        if (matcher := build_matcher(name, args, skipped)) is None:
            continue
        if (note := slow_on_pairs_note(matcher)) is not None:
            print(note, file=sys.stderr)
        results[name] = run_on_pairs(matcher, pairs)
        if hasattr(matcher, "explain"):
            explained_pairs(matcher, pairs, results[name]["iou"], args.out / f"explained_{name}.png", args.examples)
        methods[name] = {k: round(results[name][k], 4 if k != "ms_per_match" else 2)
                         for k in ("auc", "hit_rate", "ms_per_match")}
        results[name]["config"] = matcher.config.to_record()
        print(f"{name}: success AUC {methods[name]['auc']:.3f}, centre in box {methods[name]['hit_rate']:.3f}, "
              f"{methods[name]['ms_per_match']:.1f} ms per match")
    write_json(args.out / "results.json", dict(config=config, n_pairs=len(pairs), skipped=skipped, methods={
        n: {k: v for k, v in r.items() if k != "iou"} | {"iou": r["iou"].round(4).tolist()} for n, r in results.items()}))
    success_plot({n: r["success_curve"] for n, r in results.items()}, args.out / "success.png", len(pairs))
    print(json.dumps({"methods": with_ratio_to_pixel_ncc(methods), "host": host_record(config)}))


def main() -> None:
    args = _runtime_env.parse_cli(MatchingArgs, __file__, description=__doc__)
    if args.methods is None:
        args.methods = PAIR_METHODS if args.pairs is not None else BENCHMARK_METHODS[args.variant]
    args.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    config = dict(asdict(args), out=str(args.out), frames=str(args.frames), pairs=str(args.pairs),
                  python=platform.python_version(), torch=torch.__version__, opencv=cv2.__version__,
                  omp_wait_policy=os.environ["OMP_WAIT_POLICY"], cpu_count=os.cpu_count(),
                  started=time.strftime("%Y-%m-%d %H:%M:%S"), load_1min=round(os.getloadavg()[0], 2))
    write_json(args.out / "config.json", config)
    if args.pairs is not None:
        return main_pairs(args, config)

    frames, rejected = load_or_render(args)
    frames = Frames(**{k: v if v is None else v[:args.scenes] for k, v in vars(frames).items()})
    zoom = None
    if args.zoom is not None:
        frames, zoom = zoom_frames(frames, *args.zoom, seed=args.first_seed)
    summaries, predictions, skipped = {}, {}, {}
    matchers = {name: matcher for name in args.methods if (matcher := build_matcher(name, args, skipped)) is not None}
    if frames.goal_images is None and (needing := [name for name, m in matchers.items() if m.uses_context]):
        sys.exit(f"benchmark_matching: {', '.join(needing)} need each template's goal image, and {args.frames} was "
                 "saved without them (before they were kept); delete it and run again to render the frames with them")
    for name, matcher in matchers.items():
        result = run_method(matcher, frames)
        summaries[name] = summarise(result, frames, zoom)
        summaries[name]["config"] = matcher.config.to_record()
        if hasattr(matcher, "extractor"):
            summaries[name]["layer"] = matcher.extractor.name
            summaries[name]["batched_ms_per_image"] = batched_ms_per_image(matcher, frames)
        if hasattr(matcher, "explain"):
            summaries[name]["miss_causes"] = miss_causes(matcher, frames, result["predictions"])
        predictions[name] = result["predictions"]

    table = markdown_table(summaries)
    (args.out / "table.md").write_text(f"{len(frames)} frames, {args.threads} threads, device {args.device}\n\n{table}")
    write_json(args.out / "results.json", dict(config=config, n_frames=len(frames), rejected_frames=rejected,
                                               skipped=skipped, methods=summaries))
    print(table)
    cnn_first = sorted(predictions, key=lambda n: not PRESETS[n].is_deep)
    example_grid(frames, {n: predictions[n] for n in cnn_first}, args.out / "examples.png", args.examples)
    for name, matcher in matchers.items():
        if hasattr(matcher, "explain"):
            explained_grid(matcher, frames, predictions[name], args.out / f"explained_{name}.png", args.examples)
    methods = {n: {"match_rate": round(s["match_rate"], 4), "ms_per_match": round(s["ms_per_match"], 2),
                   "ms_per_match_mean": round(s["ms_per_match_mean"], 2)} for n, s in summaries.items()}
    print(json.dumps({"methods": with_ratio_to_pixel_ncc(methods), "host": host_record(config)}))


if __name__ == "__main__":
    main()
