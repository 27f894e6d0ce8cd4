"""What parallel envs buy on this machine: collection and online training at several --num-envs.

    python scripts/bench/bench_parallel.py --collect-episodes 20 --online-episodes 100 --num-envs 1 2

In one run, for each N: ``collect_demos.py --num-envs N`` (DART noise 0.3, the same seeds, so
the datasets must be identical: checked on the parquet data) and a BC-warm-started
``train_sac.py --num-envs N`` on the N = 1 dataset (evaluation reduced to one episode at the start
and end, so the time is the online episodes'). Last line: JSON with episodes/min per N, and per
N the online env steps, wall-clock seconds and env steps/s, plus the N > 1 / N = 1 ratios.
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
import torch  # noqa: E402

from pipeline.data.validate import parquet_bytes  # noqa: E402
from pipeline.rl.train import TrainConfig, train  # noqa: E402


@dataclass
class BenchArgs:
    collect_episodes: int = 20
    """Episodes recorded per N."""
    online_episodes: int = 100
    """Online training episodes per N."""
    num_envs: tuple[int, ...] = (1, 2)
    """Values of N to compare (the first is the baseline)."""
    out: Path | None = None
    """Keep datasets and runs here (default: a temporary directory, deleted)."""
    verbose: bool = False
    """Let third-party warnings and logs through."""


def main(argv=None) -> dict:
    args = _runtime_env.parse_cli(BenchArgs, __file__, args=argv, description=__doc__)
    work = args.out or Path(tempfile.mkdtemp(prefix="bench_parallel_"))
    work.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    collection, training = {}, {}
    try:
        for n in args.num_envs:
            print(f"== collection, --num-envs {n}")
            summary = collect_demos.main(["--episodes", str(args.collect_episodes), "--root", str(work / f"demos_n{n}"),
                                          "--noise", "0.3", "--num-envs", str(n), "--overwrite"])
            collection[n] = summary["episodes_per_min"]
        base = args.num_envs[0]
        identical = all(parquet_bytes(work / f"demos_n{n}") == parquet_bytes(work / f"demos_n{base}")
                        for n in args.num_envs)
        for n in args.num_envs:
            print(f"== online training, --num-envs {n}")
            out = work / f"train_n{n}"
            shutil.rmtree(out, ignore_errors=True)
            start = time.perf_counter()
            result = train(TrainConfig(out=out, bc_warmstart=True, demos=work / f"demos_n{base}",
                                       online_episodes=args.online_episodes, num_envs=n,
                                       eval_every=args.online_episodes + 1, eval_episodes=1, final_eval_episodes=1))
            seconds = time.perf_counter() - start
            training[n] = dict(env_steps=result["env_steps"], wall_clock_s=round(seconds, 1),
                               env_steps_per_s=round(result["env_steps"] / seconds, 2))
    finally:
        if args.out is None:
            shutil.rmtree(work, ignore_errors=True)
    base = args.num_envs[0]
    report = dict(
        collection_episodes_per_min=collection,
        collection_datasets_identical=identical,
        training=training,
        ratios_vs_first={n: dict(collection=round(collection[n] / collection[base], 2),
                                 training_env_steps_per_s=round(training[n]["env_steps_per_s"]
                                                                / training[base]["env_steps_per_s"], 2))
                         for n in args.num_envs},
    )
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
