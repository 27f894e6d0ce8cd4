"""Paper Table 1 on our scenes: match rate and time per match of SIFT, ORB, pixel NCC and CNN NCC.

    python scripts/benchmark_matching.py --scenes 500 --out outputs/matching
    python scripts/benchmark_matching.py --zoom 0.7 1.4          # images zoomed about their centre
    python scripts/benchmark_matching.py --variant realistic     # the task's realistic scenes
    python scripts/benchmark_matching.py --pairs ../shared/data/KTMdata   # real image pairs

Scenes: writes results.json, table.md, examples.png, config.json and, per CNN method (cnn_*, hncc_*),
explained_NAME.png (the look-alikes cut out of each goal picture, the part of the template that scored
the match and the best score near the target, on misses and hits) into --out; results.json and table.md
also sort each CNN method's misses by how its first grid scored the target's place against the match's
(``benchmark.miss_causes``) and, for a cascade (``*_cascade``), count the frames its whole template's pass
decided and those it escalated, with each part's match rate and median ms (see
``pipeline.perception.benchmark`` for the protocol); the last line printed is one JSON object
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
import _runtime_env  # noqa: F401,E402  (before torch)

import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import torch  # noqa: E402
import tyro  # noqa: E402

from pipeline.perception import (MATCHER_NAMES, HierarchicalNCCMatcher, MatcherName, TemplateMatcher,  # noqa: E402
                                 make_matcher)
from pipeline.perception.benchmark import (Frames, batched_ms_per_image, example_grid, explained_grid,  # noqa: E402
                                           markdown_table, miss_causes, render_frames, run_method, summarise,
                                           write_json, zoom_frames)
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
    methods: tuple[MatcherName, ...] = MATCHER_NAMES
    """Methods to compare; CNN methods whose weights are missing are skipped with a note."""
    threads: int = 2
    """Torch and OpenCV threads."""
    device: str = "cpu"
    """Torch device of the CNN matchers."""
    hncc_scales: tuple[float, ...] | None = None
    """Template scales of the hncc_* matchers (default: theirs; 1.0 = no scale search)."""
    hncc_weights: tuple[float, ...] | None = None
    """Fusion weight per tap of the hncc_* matchers, e.g. 1 2 0 (default: theirs); a weight of 0 leaves
    that tap out, and the backbone pass stops before it (one scale without block 7: docs/design.md, stop 37)."""
    hncc_verify: bool = True
    """Let the hncc_* matchers verify ambiguous peaks at twice the resolution (``Verification``);
    --no-hncc-verify matches once, on the first grid only."""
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


DEEP_PREFIXES = ("cnn_", "hncc_")


def build_matcher(name: str, args, skipped: dict) -> TemplateMatcher | None:
    """The matcher called ``name``, or None (noted in ``skipped``) if its weights are missing."""
    kwargs = dict(device=args.device) if name.startswith(DEEP_PREFIXES) else {}
    if name.startswith("hncc_") and args.hncc_scales:
        kwargs["scales"] = tuple(args.hncc_scales)
    if name.startswith("hncc_") and args.hncc_weights:
        kwargs["weights"] = tuple(args.hncc_weights)
    if name.startswith("hncc_") and not args.hncc_verify:
        kwargs["verification"] = None
    try:
        return make_matcher(name, **kwargs)
    except MissingWeightsError as error:
        skipped[name] = str(error)
        print(f"skipping {name}: {error}", file=sys.stderr)
        return None
    except ValueError as error:  # e.g. --hncc-weights of the wrong length
        sys.exit(f"benchmark_matching: {name}: {error}")


def host_record(config: dict) -> dict:
    """What makes ms from two runs incomparable: OpenMP's wait policy, threads, and the 1-minute load
    average when the run started and now (docs/design.md: the same match took 17-28 ms in one hour);
    and the run's peak resident memory, GB (KTM's smallest templates are enlarged 5x with their images:
    12 GB with the halves' matchers, docs/design.md, stop 38)."""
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
    """What to expect before a scale-searching, verifying hncc matcher runs on real photographs (up to
    1280 x 720 px: a median 2.2 s per KTM pair at 1 thread here, stop 31; the halves 8-25 s, stop 33), and
    the faster setting."""
    if not isinstance(matcher, HierarchicalNCCMatcher) or not matcher.estimates_scale or matcher.verification is None:
        return None
    cost = ("scores four halves of every template: on the KTM photographs that took 8-25 s per pair at 1 thread on "
            "a busy host (the 200 pairs 40 min to over an hour), and up to 12 GB of memory on the smallest templates, "
            "which are enlarged 5x with their images" if matcher.parts == "halves" else
            "on the KTM photographs that took a median 2.2 s per pair at 1 thread (the 200 pairs about 12 min)")
    return (f"note: {matcher.name} searches {len(matcher.scales)} scales and verifies ambiguous peaks, and {cost}; "
            "--hncc-scales 1.0 --no-hncc-verify took 0.46 s for the whole template, and scored higher there for hncc "
            "and its look-alikes (docs/design.md, 'Real image pairs')")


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
        print(f"{name}: success AUC {methods[name]['auc']:.3f}, centre in box {methods[name]['hit_rate']:.3f}, "
              f"{methods[name]['ms_per_match']:.1f} ms per match")
    write_json(args.out / "results.json", dict(config=config, n_pairs=len(pairs), skipped=skipped, methods={
        n: {k: v for k, v in r.items() if k != "iou"} | {"iou": r["iou"].round(4).tolist()} for n, r in results.items()}))
    success_plot({n: r["success_curve"] for n, r in results.items()}, args.out / "success.png", len(pairs))
    print(json.dumps({"methods": with_ratio_to_pixel_ncc(methods), "host": host_record(config)}))


def main() -> None:
    args = tyro.cli(MatchingArgs, description=__doc__)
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
    cnn_first = sorted(predictions, key=lambda n: not n.startswith(DEEP_PREFIXES))
    example_grid(frames, {n: predictions[n] for n in cnn_first}, args.out / "examples.png", args.examples)
    for name, matcher in matchers.items():
        if hasattr(matcher, "explain"):
            explained_grid(matcher, frames, predictions[name], args.out / f"explained_{name}.png", args.examples)
    methods = {n: {"match_rate": round(s["match_rate"], 4), "ms_per_match": round(s["ms_per_match"], 2),
                   "ms_per_match_mean": round(s["ms_per_match_mean"], 2)} for n, s in summaries.items()}
    print(json.dumps({"methods": with_ratio_to_pixel_ncc(methods), "host": host_record(config)}))


if __name__ == "__main__":
    main()
