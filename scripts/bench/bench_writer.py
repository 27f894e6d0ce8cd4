"""Time ``DemoWriter.add_frame`` and ``end_episode`` (save, commit) on synthetic 20-frame episodes, without a
simulator.

    python scripts/bench/bench_writer.py --root reports/bench_writer --episodes 8

Compare two source trees by running it with each on ``PYTHONPATH`` at the same time (the commit's
cost is a ratio, not an absolute); a tree of dataset schema 1 (no goal image) is written with its own
columns. Last printed line: one JSON object (seconds per ``end_episode``, per episode's 20 ``add_frame``
calls, the CPU seconds of both (all threads: less moved by other jobs than wall-clock) and the
dataset's bytes).
"""

import inspect
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import _paths  # noqa: F401,E402  (scripts/ on sys.path)
import _runtime_env  # noqa: E402  (before torch)

import numpy as np  # noqa: E402


from pipeline.data import DemoWriter  # noqa: E402


@dataclass
class WriterArgs:
    root: Path
    """Dataset directory (replaced)."""
    episodes: int = 8
    """Episodes written and timed."""


def main(argv=None) -> dict:
    args = _runtime_env.parse_cli(WriterArgs, __file__, args=argv, description=__doc__)
    if args.root.exists():
        shutil.rmtree(args.root)
    takes_seed = "seed" in inspect.signature(DemoWriter.end_episode).parameters  # trees before the run log
    schema_2 = "goal_image" in inspect.signature(DemoWriter.add_frame).parameters

    def frame_kwargs(image, goal_image):
        if schema_2:
            return dict(image=image, goal_image=goal_image, truth=np.zeros(11))
        return dict(image=image, environment_state=np.zeros(11))

    times, adding, cpu = [], [], []
    with DemoWriter(args.root) as writer:
        for episode in range(args.episodes):
            rng = np.random.default_rng(episode)
            image = rng.integers(0, 255, (256, 256, 3), dtype=np.uint8)
            start, cpu_start = time.perf_counter(), time.process_time()
            for t in range(20):
                writer.add_frame(**frame_kwargs(image=np.roll(image, t, axis=1), goal_image=image),
                                 state=rng.normal(size=5), action=rng.normal(size=2), reward=-1.0,
                                 done=t == 19, truncated=t == 19, success=False)
            adding.append(time.perf_counter() - start)
            start = time.perf_counter()
            writer.end_episode(**({"seed": episode} if takes_seed else {}))
            times.append(time.perf_counter() - start)
            cpu.append(time.process_time() - cpu_start)
    result = dict(tree=os.path.dirname(os.path.dirname(os.path.abspath(__import__("pipeline").__file__))),
                  episodes=args.episodes, end_episode_s_median=round(float(np.median(times)), 3),
                  end_episode_s_mean=round(float(np.mean(times)), 3),
                  add_frames_s_median=round(float(np.median(adding)), 3), schema=2 if schema_2 else 1,
                  episode_cpu_s_median=round(float(np.median(cpu)), 3),
                  dataset_bytes=sum(f.stat().st_size for f in args.root.rglob("*") if f.is_file()))
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
