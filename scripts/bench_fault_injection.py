"""Fault injection for crash-safe collection: seeded SIGKILLs of collect_demos.py, and a full disk.

    python scripts/bench_fault_injection.py --kills 30        # the benchmark (tens of minutes)
    python scripts/bench_fault_injection.py --kills 2 --episodes 3 --disk-mb 6

A clean collection of ``--episodes`` episodes is the reference. Then, chain after chain, a fresh
collection into a new root is killed (SIGKILL) after a delay drawn from a seeded generator, the
killed dataset is checked, a ``--resume`` of it is killed the same way and checked, and a last
``--resume`` completes it. After every kill:

- the dataset loads with ``LeRobotDataset`` (its last frame decodes) and ``check_dataset`` finds
  nothing wrong, or, when no episode was committed yet, there is no dataset;
- it holds at least the episodes seen committed (``meta/info.json`` is polled every 20 ms while the
  collector runs; every read must parse) and every one of them is identical to the clean run's;

and the completed dataset is identical to the clean one: every data, video and metadata file
byte for byte, ``stats.json`` value for value and the run log's seeds. The full-disk case records
into a ``--disk-mb`` tmpfs mounted in a private mount namespace (``unshare``; skipped where that is
not allowed), checks the dataset left when the disk filled, and completes it with ``--resume`` on
the normal disk. Collectors run as children of a forkserver that has imported the collector
already, so that a kill does not pay for the imports again.

Last printed line: ``{"kills": N, "loadable": N, "episodes_lost": 0, ...}``.
"""

import argparse
import json
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _runtime_env  # noqa: F401,E402  (before torch)

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
POLL_S = 0.02


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kills", type=int, default=30, help="SIGKILLs in all (half of fresh runs, half of resumes)")
    parser.add_argument("--episodes", type=int, default=4, help="episodes each dataset is completed to")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill delays (and of the first episode)")
    parser.add_argument("--disk-mb", type=float, default=6.0, help="size of the full-disk tmpfs (0: skip that case)")
    parser.add_argument("--work", type=Path, default=None, help="scratch directory (default: a temporary one)")
    parser.add_argument("--collect-args", default="--matcher pixel_ncc --num-distractors 0",
                        help="extra collect_demos.py flags (cheap settings keep each run short)")
    return parser.parse_args(argv)


# ---------------------------------------------------------------------------------- collectors
def _collect(argv: list[str], log: str) -> None:
    """Forkserver child: run collect_demos.main with its output in ``log``; exit with its status."""
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    import collect_demos
    sys.exit(collect_demos.exit_status(collect_demos.main(argv)))


def _committed(root: Path) -> int:
    """Episodes ``meta/info.json`` at ``root`` says are committed (0 without a dataset); raises if torn."""
    try:
        text = (root / "meta" / "info.json").read_text()
    except FileNotFoundError:
        return 0
    return json.loads(text)["total_episodes"]


def run_collector(ctx, argv: list[str], root: Path, log: Path, kill_after: float | None) -> dict:
    """Run one collection; SIGKILL it after ``kill_after`` s (None: let it finish). Returns what was
    seen: the exit code, whether it was killed, the most episodes seen committed, torn reads."""
    process = ctx.Process(target=_collect, args=(argv, str(log)))
    start = time.perf_counter()
    process.start()
    seen, torn, first_commit = _committed(root), 0, None
    killed = False
    while process.is_alive():
        elapsed = time.perf_counter() - start
        if kill_after is not None and elapsed >= kill_after:
            process.kill()
            killed = True
            break
        try:
            now = _committed(root)
        except (ValueError, KeyError):
            torn += 1
        else:
            if now > seen and first_commit is None:
                first_commit = elapsed
            seen = max(seen, now)
        time.sleep(POLL_S)
    process.join()
    return dict(exitcode=process.exitcode, killed=killed, seen=seen, torn=torn, first_commit=first_commit,
                seconds=time.perf_counter() - start)


# ---------------------------------------------------------------------------------- checks
def _load(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    dataset = LeRobotDataset(f"local/{root.name}", root=root)
    dataset[len(dataset) - 1]  # decodes the last frame of the last episode
    return dataset


def _episode_files(root: Path, episode: int) -> list[Path]:
    """Relative paths of the files of one episode (one file per episode: file index = episode index)."""
    name = f"chunk-{episode // 1000:03d}/file-{episode % 1000:03d}"
    return [Path("data") / f"{name}.parquet", Path("meta/episodes") / f"{name}.parquet",
            *(key.relative_to(root) / f"{name}.mp4" for key in (root / "videos").iterdir())]


def same_episodes(root: Path, clean: Path, episodes: int) -> bool:
    """Episodes 0..episodes-1 of ``root`` are byte-identical to ``clean``'s."""
    return all((root / f).read_bytes() == (clean / f).read_bytes()
               for episode in range(episodes) for f in _episode_files(clean, episode))


def same_dataset(root: Path, clean: Path) -> bool:
    """Every file identical, ``stats.json`` value for value, the same seeds in the run logs."""
    from pipeline.data.staging import dataset_files
    files = [f for f in dataset_files(clean) if f.name not in ("stats.json", "collect_runs.json")]
    if dataset_files(root) != dataset_files(clean) or any((root / f).read_bytes() != (clean / f).read_bytes()
                                                           for f in files):
        return False
    stats = [json.loads((r / "meta" / "stats.json").read_text()) for r in (root, clean)]
    seeds = [[s for run in json.loads((r / "collect_runs.json").read_text()) for s in run.get("seeds", [])]
             for r in (root, clean)]
    return _close(*stats) and seeds[0] == seeds[1]


def _close(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    return np.allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), rtol=1e-9, atol=0)


def check_after_fault(root: Path, clean: Path, seen: int) -> dict:
    """What a fault left at ``root``: loadable, consistent, holding >= ``seen`` episodes identical to ``clean``'s."""
    from pipeline.data import check_dataset
    if not root.exists():
        return dict(loadable=True, episodes=0, lost=seen, identical=True, no_dataset=True)
    try:
        episodes = _load(root).num_episodes
        loadable = check_dataset(root).ok
    except Exception as error:  # noqa: BLE001 - report, do not stop the benchmark
        print(f"  NOT LOADABLE {root}: {type(error).__name__}: {error}", file=sys.stderr)
        return dict(loadable=False, episodes=0, lost=seen, identical=False, no_dataset=False)
    return dict(loadable=loadable, episodes=episodes, lost=max(0, seen - episodes),
                identical=same_episodes(root, clean, episodes), no_dataset=False)


# ---------------------------------------------------------------------------------- the cases
def kill_chains(ctx, args, work: Path, clean: Path, timing: dict, rng: np.random.Generator) -> dict:
    base = ["--seed", str(args.seed), *args.collect_args.split()]
    per_episode = (timing["seconds"] - timing["first_commit"]) / max(1, args.episodes - 1)
    kills, results, chains = 0, [], []
    while kills < args.kills:
        root = work / f"chain{len(chains):02d}"
        for stage in range(2):
            have = _committed(root)
            if have >= args.episodes or kills >= args.kills:
                break
            fresh = not root.exists()
            # startup (until the first commit) plus the episodes still to record, and a margin
            window = timing["first_commit"] + (args.episodes - have) * per_episode
            delay = float(rng.uniform(0.3 * timing["first_commit"], 1.05 * window))
            argv = [*base, "--root", str(root), "--episodes", str(args.episodes - have), *([] if fresh else ["--resume"])]
            seen = run_collector(ctx, argv, root, work / f"{root.name}.log", delay)
            if not seen["killed"]:
                continue  # it finished before the kill: no fault injected
            kills += 1
            result = dict(check_after_fault(root, clean, seen["seen"]), fresh=fresh, delay=round(delay, 2),
                          seen=seen["seen"], torn=seen["torn"])
            results.append(result)
            print(f"kill {kills}/{args.kills} ({'fresh' if fresh else 'resumed'} run, after {delay:.1f} s): "
                  f"{result}", file=sys.stderr)
        completed = complete(ctx, base, root, work, args.episodes)
        chains.append(completed and same_dataset(root, clean))
        print(f"chain {len(chains)}: completed by --resume, identical to the clean run: {chains[-1]}", file=sys.stderr)
        shutil.rmtree(root, ignore_errors=True)
    return dict(kills=kills, fresh_kills=sum(r["fresh"] for r in results),
                resumed_kills=sum(not r["fresh"] for r in results),
                loadable=sum(r["loadable"] for r in results), episodes_lost=sum(r["lost"] for r in results),
                identical_after_kill=sum(r["identical"] for r in results),
                no_dataset_yet=sum(r["no_dataset"] for r in results), torn_reads=sum(r["torn"] for r in results),
                chains=len(chains), completed_identical=sum(chains))


def complete(ctx, base: list[str], root: Path, work: Path, episodes: int) -> bool:
    """Resume (or start) ``root`` to ``episodes`` episodes; True if the collector succeeded."""
    have = _committed(root)
    if have >= episodes:
        return True
    argv = [*base, "--root", str(root), "--episodes", str(episodes - have), *(["--resume"] if root.exists() else [])]
    return run_collector(ctx, argv, root, work / f"{root.name}.log", None)["exitcode"] == 0


def mount_namespace_prefix() -> list[str] | None:
    """An ``unshare`` command line that gives a private mount namespace where tmpfs can be mounted."""
    for prefix in (["unshare", "-m"], ["unshare", "-rm"]):
        if shutil.which(prefix[0]) is None:
            continue
        probe = subprocess.run([*prefix, "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt"], capture_output=True)
        if probe.returncode == 0:
            return prefix
    return None


def full_disk_case(ctx, args, work: Path, clean: Path) -> dict:
    """Record into a small tmpfs until it is full, check what is left, complete it on the normal disk."""
    prefix = mount_namespace_prefix()
    if prefix is None:
        return dict(skipped="cannot mount a tmpfs here (no unshare / mount permission)")
    mount, saved = work / "small_disk", work / "disk_full"
    mount.mkdir()
    collect = [sys.executable, str(REPO / "scripts" / "collect_demos.py"), "--seed", str(args.seed),
               *args.collect_args.split(), "--episodes", str(args.episodes), "--root", str(mount / saved.name)]
    script = (f'mount -t tmpfs -o size={int(args.disk_mb * 1024)}k tmpfs "{mount}" || exit 97; '
              f'{" ".join(collect)}; code=$?; cp -a "{mount / saved.name}" "{saved}" 2>/dev/null; exit $code')
    result = subprocess.run([*prefix, "sh", "-c", script], capture_output=True, text=True, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    if result.returncode == 97:
        return dict(skipped="mounting the tmpfs failed")
    lines = result.stdout.strip().splitlines()
    summary = json.loads(lines[-1]) if lines else {}
    committed = summary.get("dataset_episodes", 0)
    check = check_after_fault(saved, clean, committed)
    completed = complete(ctx, ["--seed", str(args.seed), *args.collect_args.split()], saved, work, args.episodes)
    return dict(disk_mb=args.disk_mb, exitcode=result.returncode, error=summary.get("error"),
                committed=committed, loadable=check["loadable"], episodes_lost=check["lost"],
                identical_after_fault=check["identical"],
                completed_identical=completed and same_dataset(saved, clean))


def run(args) -> dict:
    work = args.work or Path(tempfile.mkdtemp(prefix="fault_injection_"))
    work.mkdir(parents=True, exist_ok=True)
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["collect_demos"])
    sys.path.insert(0, str(REPO / "scripts"))
    start = time.perf_counter()
    clean = work / "clean"
    timing = run_collector(ctx, ["--seed", str(args.seed), *args.collect_args.split(), "--root", str(clean),
                                 "--episodes", str(args.episodes)], clean, work / "clean.log", None)
    if timing["exitcode"] != 0 or timing["first_commit"] is None:
        raise RuntimeError(f"the clean collection failed: see {work / 'clean.log'}")
    rng = np.random.default_rng(args.seed)
    summary = kill_chains(ctx, args, work, clean, timing, rng)
    summary["disk_full"] = full_disk_case(ctx, args, work, clean) if args.disk_mb > 0 else dict(skipped="--disk-mb 0")
    summary |= dict(episodes=args.episodes, clean_run_s=round(timing["seconds"], 1),
                    seconds=round(time.perf_counter() - start, 1), work=str(work))
    return summary


def main(argv=None) -> dict:
    summary = run(parse_args(argv))
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
