"""Record mink-expert demonstrations of UR5eVisualServo-v1 into a LeRobot v3 dataset.

    python scripts/collect_demos.py --episodes 100
    python scripts/collect_demos.py --episodes 50 --resume          # append 50 more (next seeds)
    lerobot-dataset-viz --repo-id local/ur5e_servo_demos --root datasets/ur5e_servo_demos --episode-index 0

Episode i uses seed ``--seed + i`` (continuing after the dataset's existing episodes with
``--resume``). Every finished episode is committed atomically: Ctrl-C (it stops after the episode in
progress; a second one abandons it), a SIGKILL or a full disk lose at most the episode in flight, and
``--resume`` checks (and if needed repairs) the dataset and refuses other data-defining settings
(matcher, noise, distractors, control mode). The run's config and the seeds it wrote are logged in
``<root>/collect_runs.json``. Last printed line: one JSON summary (``interrupted``, ``error``); the exit
status is 0 only if all requested episodes were written (130 after Ctrl-C, 1 after an error).
"""

import argparse
import json
import signal
import sys
import time
from dataclasses import asdict
from pathlib import Path

import _runtime_env  # noqa: F401,E402  (before torch)

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from pipeline.data import DemoWriter, check_dataset  # noqa: E402
from pipeline.data.collect import CollectConfig, expert_episodes  # noqa: E402

DEFAULT_NAME = "ur5e_servo_demos"


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=100, help="episodes to record in this run")
    parser.add_argument("--root", type=Path, default=None, help=f"dataset directory (default datasets/{DEFAULT_NAME})")
    parser.add_argument("--repo-id", default=None, help="LeRobot repo id (default local/<root name>)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    parser.add_argument("--noise", type=float, default=0.0, help="DART noise std on executed actions (0 = none)")
    parser.add_argument("--num-envs", type=int, default=1, help="parallel simulator processes")
    parser.add_argument("--matcher", default="cnn_mobilenet_v2", help="matcher producing observation.state")
    parser.add_argument("--num-distractors", type=int, default=4)
    parser.add_argument("--with-vz", action="store_true", help="3-axis action (v_x, v_y, v_z)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--resume", action="store_true", help="append to an existing dataset of the same schema")
    group.add_argument("--overwrite", action="store_true", help="delete an existing dataset at --root first")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    if args.noise < 0:
        parser.error("--noise must be >= 0")
    args.root = args.root or Path("datasets") / DEFAULT_NAME
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    config = CollectConfig(matcher=args.matcher, noise=args.noise, num_distractors=args.num_distractors,
                           control_mode="pd_tool_vel_z" if args.with_vz else "pd_tool_vel",
                           torch_threads=1 if args.num_envs > 1 else 2)
    try:
        writer = DemoWriter(args.root, args.repo_id, num_axes=3 if args.with_vz else 2,
                            resume=args.resume, overwrite=args.overwrite, settings=config.data_settings(),
                            run_info=dict(args={k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                                          config=asdict(config)))
    except (OSError, ValueError) as error:  # exists / not a directory / schema / settings / damaged
        sys.exit(f"collect_demos: {error}")
    if writer.repair_report:
        print(f"collect_demos: {writer.repair_report}", file=sys.stderr)
    episodes, start, interrupted, error = [], time.perf_counter(), False, None
    with writer:
        first_seed = args.seed + (writer.num_episodes if args.resume else 0)
        seeds = list(range(first_seed, first_seed + args.episodes))
        if repeated := sorted(writer.recorded_seeds.intersection(seeds)):
            sys.exit(f"collect_demos: {args.root} already holds episodes of seeds {repeated[0]}..{repeated[-1]}; "
                     "choose another --seed")
        progress = tqdm(expert_episodes(seeds, config, args.num_envs), total=len(seeds), unit="episode")
        stop = _StopOnCtrlC()
        try:
            for episode in progress:
                for frame in episode.frames:
                    writer.add_frame(**frame)
                episodes.append(episode)
                writer.end_episode(seed=episode.seed)
                progress.set_postfix(success=f"{np.mean([e.success for e in episodes]):.2f}",
                                     px=f"{episode.final_px_error:.2f}")
                if stop.requested:
                    break
        except KeyboardInterrupt:  # the second Ctrl-C: abandon the episode in progress
            interrupted = True
        except OSError as exc:  # e.g. the disk is full: every committed episode is intact
            error = f"{type(exc).__name__}: {exc}"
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
        frames=sum(len(e.frames) for e in episodes), interrupted=interrupted, error=error,
        dataset_episodes=total_episodes, dataset_frames=total_frames,
        success_rate=float(np.mean([e.success for e in episodes])) if episodes else 0.0,
        median_final_px_error=float(np.median([e.final_px_error for e in episodes])) if episodes else None,
        median_steps_to_threshold=float(np.median(steps)) if steps else None,
        episodes_per_min=round(len(episodes) / minutes, 2) if minutes > 0 else None,
    )
    print(json.dumps(summary))
    return summary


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
