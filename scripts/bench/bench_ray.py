"""Collection through Ray against local worker processes, and how fast the driver can write.

    python scripts/bench/bench_ray.py --episodes 20 --workers 2

In one run: ``collect_demos.py --num-envs W`` (local worker processes) and ``collect_demos.py
--ray --num-envs W`` (a local Ray instance with W actors), the same seeds, episodes/min of each
and whether the parquet data are byte-identical; then the driver's write limit: the episodes of
the Ray run, already in memory, written into a fresh dataset with ``DemoWriter`` (video encoding
included), episodes/s. That limit is what any number of workers can feed one driver. Last
line: JSON.
"""

import json
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import _paths  # noqa: F401,E402  (scripts/ on sys.path)
import _runtime_env  # (before torch)


import collect_demos  # noqa: E402

from pipeline.data import DemoWriter  # noqa: E402
from pipeline.data.collect import CollectConfig, demonstration_episodes  # noqa: E402
from pipeline.data.validate import parquet_bytes  # noqa: E402


@dataclass
class BenchArgs:
    episodes: int = 20
    """Episodes per collection run."""
    workers: int = 2
    """Local worker processes and Ray actors."""
    seed: int = 0
    """Seed of the first episode."""
    verbose: bool = False
    """Let third-party warnings and logs through."""


def main(argv=None) -> dict:
    args = _runtime_env.parse_cli(BenchArgs, __file__, args=argv, description=__doc__)
    work = Path(tempfile.mkdtemp(prefix="bench_ray_"))
    common = ["--episodes", str(args.episodes), "--seed", str(args.seed), "--noise", "0.3",
              "--num-envs", str(args.workers)]
    try:
        print(f"== local: {args.workers} worker processes")
        local = collect_demos.main(["--root", str(work / "local"), *common])
        print(f"== Ray: {args.workers} actors")
        remote = collect_demos.main(["--root", str(work / "ray"), *common, "--ray"])
        print("== driver write limit")
        seeds = list(range(args.seed, args.seed + args.episodes))
        episodes = list(demonstration_episodes(seeds, CollectConfig(noise=0.3), args.workers, ray_address="local"))
        start = time.perf_counter()
        with DemoWriter(work / "write_only") as writer:
            for episode in episodes:
                for frame in episode.frames:
                    writer.add_frame(**frame)
                writer.end_episode()
        write_seconds = time.perf_counter() - start
        identical = parquet_bytes(work / "local") == parquet_bytes(work / "ray")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    frames = sum(len(e.frames) for e in episodes)
    report = dict(workers=args.workers, episodes=args.episodes,
                  local_episodes_per_min=local["episodes_per_min"], ray_episodes_per_min=remote["episodes_per_min"],
                  ray_over_local=round(remote["episodes_per_min"] / local["episodes_per_min"], 3),
                  parquet_identical=identical,
                  driver_write_episodes_per_s=round(args.episodes / write_seconds, 2),
                  driver_write_frames_per_s=round(frames / write_seconds, 1))
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
