"""Decode speed of a demo dataset's wrist video through lerobot with each video backend.

    python scripts/bench/bench_video_decode.py --root datasets/default_demos [--frames 200]

Reads the same frames (``LeRobotDataset.__getitem__``, which decodes the video frame at each
timestamp) with ``torchcodec`` (needs the system FFmpeg libraries that ``make setup`` installs)
and ``pyav``, alternating the backends over ``--repeats`` rounds so machine load hits both alike.
Checks that both decode the same pixels (mean absolute difference). Last line: JSON with frames/s
per backend and their ratio.
"""

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import _paths  # noqa: F401,E402  (scripts/ on sys.path)
import _runtime_env  # (before torch)

import numpy as np  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

from pipeline.data import IMAGE_KEY  # noqa: E402

BACKENDS = ("torchcodec", "pyav")


@dataclass
class BenchArgs:
    root: Path
    """A LeRobot dataset written by collect_demos.py."""
    frames: int = 200
    """Frames read per round (the first N)."""
    repeats: int = 3
    """Rounds, alternating the backends."""
    verbose: bool = False
    """Let third-party warnings and logs through."""


def decode(root: Path, backend: str, indices: list[int]) -> tuple[float, np.ndarray]:
    """Seconds to read ``indices`` (dataset opened fresh) and the last frame read, (3, H, W) float."""
    dataset = LeRobotDataset(f"local/{root.name}", root=root, video_backend=backend)
    start = time.perf_counter()
    for i in indices:
        frame = dataset[i][IMAGE_KEY]
    return time.perf_counter() - start, frame.numpy()


def main(argv=None) -> dict:
    args = _runtime_env.parse_cli(BenchArgs, __file__, args=argv, description=__doc__)
    if not (args.root / "meta" / "info.json").is_file():
        sys.exit(f"bench_video_decode: --root {args.root} is not a LeRobot dataset (no meta/info.json)")
    total = LeRobotDataset(f"local/{args.root.name}", root=args.root, video_backend="pyav").num_frames
    indices = list(range(min(args.frames, total)))
    seconds = {b: [] for b in BACKENDS}
    last = {}
    for _ in range(args.repeats):
        for backend in BACKENDS:
            elapsed, last[backend] = decode(args.root, backend, indices)
            seconds[backend].append(elapsed)
    fps = {b: round(len(indices) / float(np.median(s)), 1) for b, s in seconds.items()}
    result = dict(root=str(args.root), frames=len(indices), frames_per_s=fps,
                  torchcodec_over_pyav=round(fps["torchcodec"] / fps["pyav"], 2),
                  mean_abs_pixel_difference=float(np.abs(last["torchcodec"] - last["pyav"]).mean() * 255))
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
