"""Record mink-expert demonstrations of UR5eVisualServo-v1 into a LeRobot v3 dataset.

    python scripts/collect_demos.py                                 # the default variant's recipe -> datasets/default_demos
    python scripts/collect_demos.py --variant realistic             # that variant's recipe -> datasets/realistic_demos
    python scripts/collect_demos.py --episodes 50 --resume          # append 50 more (next seeds)
    lerobot-dataset-viz --repo-id local/default_demos --root datasets/default_demos --episode-index 0

``--variant X`` applies that variant's recipe (``pipeline/recipes.py``: matcher, episodes, DART noise,
history, probing, relocalisation); every field stays overridable (``--help`` shows the resolved values).

Episode i uses seed ``--seed + i`` (continuing after the dataset's existing episodes with
``--resume``). Every finished episode is committed atomically: Ctrl-C (it stops after the episode in
progress; a second one abandons it), a SIGKILL or a full disk lose at most the episode in flight, and
``--resume`` checks (and if needed repairs) the dataset and refuses other data-defining settings
(matcher, noise, distractors, control mode). The run's config and the seeds it wrote are logged in
``<root>/collect_runs.json``. Last printed line: one JSON summary (``interrupted``, ``error``); the exit
status is 0 only if all requested episodes were written (130 after Ctrl-C, 1 after an error).
"""

import json
import shutil
import signal
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated

import _runtime_env  # noqa: E402  (before torch)

import numpy as np  # noqa: E402
import torch  # noqa: E402
import tyro  # noqa: E402
from tqdm import tqdm  # noqa: E402

from pipeline.data import DatasetLockedError, DemoWriter, check_dataset, default_state_names  # noqa: E402
from pipeline.data.collect import CollectConfig, demonstration_episodes  # noqa: E402
from pipeline.distributed import WorkerDied, with_ray_default  # noqa: E402
from pipeline.perception import check_weights  # noqa: E402
from pipeline.perception.config import matcher_config  # noqa: E402
from pipeline.perception.weights import MissingWeightsError  # noqa: E402
from pipeline.recipes import RECIPES, demos_root, variant_in  # noqa: E402
from pipeline.servo_state import DEFAULT_SCALE_SOURCE, relocalise_problem, scale_matcher_problem  # noqa: E402
from tasks.visual_servo import UNCALIBRATED_VARIANTS  # noqa: E402


@dataclass
class CollectArgs:
    episodes: int = RECIPES["default"].demo_episodes
    """Episodes to record in this run."""
    root: Path = Path(demos_root("default"))
    """Dataset directory."""
    repo_id: str | None = None
    """LeRobot repo id stored in the metadata (default local/<root name>)."""
    seed: int = 0
    """Seed of the first episode; episode i uses seed + i (after the existing ones with --resume)."""
    num_envs: int = 1
    """Parallel simulator processes (each with its own matcher), or Ray workers with --ray."""
    ray: str | None = None
    """Run the episodes on Ray: ``--ray`` alone starts a local instance, ``--ray auto`` or
    ``--ray HOST:PORT`` joins a cluster (the ``ray`` extra: ``requirements/lock-ray.txt``)."""
    resume: bool = False
    """Append to an existing dataset of the same schema."""
    overwrite: bool = False
    """Delete an existing dataset at --root first."""
    verbose: bool = False
    """Let third-party warnings and logs through."""
    data: Annotated[CollectConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=CollectConfig)

    @classmethod
    def for_variant(cls, variant: str) -> "CollectArgs":
        """The command line's defaults under ``--variant variant``: its recipe."""
        return cls(episodes=RECIPES[variant].demo_episodes, root=Path(demos_root(variant)),
                   data=CollectConfig.for_variant(variant))


def parse_args(argv=None) -> CollectArgs:
    argv = with_ray_default(sys.argv[1:] if argv is None else argv)
    args = _runtime_env.parse_cli(CollectArgs, __file__, args=argv, default=CollectArgs.for_variant(variant_in(argv)), description=__doc__)
    relocalise = relocalise_problem(args.data.num_axes, DEFAULT_SCALE_SOURCE, args.data.relocalise)
    config = matcher_config(args.data.matcher)
    matcher = scale_matcher_problem(args.data.num_axes, config.name, config.estimates_scale)
    uncalibrated = args.data.variant in UNCALIBRATED_VARIANTS
    problems = [message for failed, message in (
        (args.episodes < 1, "--episodes must be >= 1"),
        (args.num_envs < 1, "--num-envs must be >= 1"),
        (args.data.noise < 0, "--noise must be >= 0"),
        (args.resume and args.overwrite, "--resume and --overwrite exclude each other"),
        (relocalise is not None, f"--variant {args.data.variant} --relocalise {args.data.relocalise}: {relocalise}"),
        (matcher is not None, f"--variant {args.data.variant} --matcher {args.data.matcher}: {matcher}"),
        (uncalibrated and args.data.history < 1,
         f"--variant {args.data.variant} hides the camera mount, which a policy can only identify from a history of "
         "how its actions moved the image: BC on demos without one succeeded in 1 of 20 held-out episodes; keep the "
         "recipe's --history 4 (>= 1)"),
    ) if failed]
    if problems:
        sys.exit("collect_demos: " + "; ".join(problems))
    try:
        check_weights(args.data.matcher)
    except MissingWeightsError as error:
        sys.exit(f"collect_demos: {error}")
    if uncalibrated and args.data.probe_steps < 1:
        print(f"collect_demos: warning: --probe-steps 0 on --variant {args.data.variant}: the history shows no image "
              "motion before the first servo step; the recipe's 2 probe steps gave BC 100 % (docs/design.md, "
              "\"Uncalibrated variant\")", file=sys.stderr)
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    config = args.data
    torch.set_num_threads(1 if args.num_envs > 1 else 2)  # workers have one thread each
    try:
        writer = DemoWriter(args.root, args.repo_id, num_axes=config.num_axes,
                            state_names=default_state_names(config.num_axes, config.history), resume=args.resume,
                            overwrite=args.overwrite, settings=config.data_settings(),
                            run_info=dict(args=json.loads(json.dumps(asdict(args), default=str))))
    except (OSError, ValueError, DatasetLockedError) as error:  # exists, file, schema, settings, damaged, locked
        sys.exit(f"collect_demos: {_runtime_env.one_line(error)}")
    if writer.repair_report:
        print(f"collect_demos: {writer.repair_report}", file=sys.stderr)
    episodes, frames_written, start, interrupted, error = [], 0, time.perf_counter(), False, None
    with writer:
        first_seed = args.seed + (writer.num_episodes if args.resume else 0)
        seeds = list(range(first_seed, first_seed + args.episodes))
        if repeated := sorted(writer.recorded_seeds.intersection(seeds)):
            sys.exit(f"collect_demos: {args.root} already holds episodes of seeds {repeated[0]}..{repeated[-1]}; "
                     "choose another --seed")
        progress = tqdm(demonstration_episodes(seeds, config, args.num_envs, ray_address=args.ray), total=len(seeds),
                        unit="episode")
        stop = _StopOnCtrlC()
        try:
            for episode in progress:
                for frame in episode.frames:
                    writer.add_frame(**frame)
                episodes.append(episode)
                writer.end_episode(seed=episode.seed)
                frames_written += len(episode.frames)
                episode.frames.clear()  # written: free the images
                progress.set_postfix(success=f"{np.mean([e.success for e in episodes]):.2f}",
                                     px=f"{episode.final_px_error:.2f}")
                if stop.requested:
                    break
        except KeyboardInterrupt:  # the second Ctrl-C: abandon the episode in progress
            interrupted = True
        except (OSError, WorkerDied) as exc:  # a full disk, a dead Ray worker: committed episodes are intact
            error = f"{type(exc).__name__}: {exc}{_full_disk_hint(args.root)}"
            print(f"\ncollect_demos: {error}\nThe dataset keeps its {writer.num_episodes} committed episodes; "
                  "fix the cause and continue with --resume.", file=sys.stderr)
        finally:
            stop.restore()
            del episodes[writer.episodes_written:]  # the one whose commit did not happen
        interrupted |= stop.requested
        if interrupted:
            print(f"\ninterrupted: keeping {len(episodes)} finished episodes", file=sys.stderr)
        total_episodes, total_frames = writer.num_episodes, writer.num_frames
    if args.root.exists() and error is None and not (check := check_dataset(args.root)).ok:
        error = f"the dataset is inconsistent: {check.describe()}"
    minutes = (time.perf_counter() - start) / 60
    steps = [e.steps_to_threshold for e in episodes if e.steps_to_threshold is not None]
    summary = dict(
        root=str(args.root), requested=args.episodes, episodes=len(episodes),
        frames=frames_written, interrupted=interrupted, error=error,
        dataset_episodes=total_episodes, dataset_frames=total_frames,
        success_rate=float(np.mean([e.success for e in episodes])) if episodes else 0.0,
        median_final_px_error=float(np.median([e.final_px_error for e in episodes])) if episodes else None,
        median_steps_to_threshold=float(np.median(steps)) if steps else None,
        episodes_per_min=round(len(episodes) / minutes, 2) if minutes > 0 else None,
    )
    print(json.dumps(summary))
    return summary


def _full_disk_hint(root: Path, low_bytes: int = 64 << 20) -> str:
    """A note when the disk under ``root`` is (nearly) full: lerobot's image-writer threads lose the
    ENOSPC error, so a full disk first shows up as an unreadable frame image."""
    try:
        free = shutil.disk_usage(root.parent if not root.exists() else root).free
    except OSError:
        return ""
    return f" (No space left on device: {free // 1024} KB free under {root.parent})" if free < low_bytes else ""


def exit_status(summary: dict) -> int:
    """0 if the run wrote every requested episode, 130 after Ctrl-C, 1 otherwise."""
    if summary["episodes"] == summary["requested"] and summary["error"] is None:
        return 0
    return 130 if summary["interrupted"] else 1


class _StopOnCtrlC:
    """The first Ctrl-C asks to stop after the episode in progress is written (an interrupt
    raised at an arbitrary point inside the encoder could leave it hanging); a second one raises
    KeyboardInterrupt at once."""

    def __init__(self):
        self.requested = False
        self._previous = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\nCtrl-C: stopping after the current episode (Ctrl-C again to abandon it)", file=sys.stderr)

    def restore(self):
        signal.signal(signal.SIGINT, self._previous)


if __name__ == "__main__":
    sys.exit(exit_status(main()))
