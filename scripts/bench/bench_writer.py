"""Time ``DemoWriter.end_episode`` (save, commit) on synthetic 20-frame episodes, without a simulator.

    python scripts/bench/bench_writer.py --root reports/bench_writer --episodes 8

Compare two source trees by running it with each on ``PYTHONPATH`` at the same time (the commit's
cost is a ratio, not an absolute). Last printed line: one JSON object (seconds per ``end_episode``).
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
    times = []
    with DemoWriter(args.root) as writer:
        for episode in range(args.episodes):
            rng = np.random.default_rng(episode)
            image = rng.integers(0, 255, (256, 256, 3), dtype=np.uint8)
            for t in range(20):
                writer.add_frame(image=np.roll(image, t, axis=1), state=rng.normal(size=5),
                                 environment_state=rng.normal(size=11), action=rng.normal(size=2), reward=-1.0,
                                 done=t == 19, truncated=t == 19, success=False)
            start = time.perf_counter()
            writer.end_episode(**({"seed": episode} if takes_seed else {}))
            times.append(time.perf_counter() - start)
    result = dict(tree=os.path.dirname(os.path.dirname(os.path.abspath(__import__("pipeline").__file__))),
                  episodes=args.episodes, end_episode_s_median=round(float(np.median(times)), 3),
                  end_episode_s_mean=round(float(np.mean(times)), 3))
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
