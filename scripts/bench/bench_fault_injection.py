"""Fault injection for crash-safe collection: seeded SIGKILLs of collect_demos.py, and a full disk.

    python scripts/bench/bench_fault_injection.py --kills 30        # the benchmark (tens of minutes)
    python scripts/bench/bench_fault_injection.py --kills 2 --episodes 3

A clean collection of ``--episodes`` episodes is the reference. Then, chain after chain, a fresh
collection into a new root is killed (SIGKILL) at a moment drawn from a seeded generator (after
its m-th commit, m uniform, plus a delay uniform over one episode's duration; m = 0: during start-up
and the first episode), the killed dataset is checked, a ``--resume`` of it is killed the same way
and checked, and a last ``--resume`` completes it. After every kill:

- the dataset loads with ``LeRobotDataset`` (its last frame decodes) and ``check_dataset`` finds
  nothing wrong, or, when no episode was committed yet, there is no dataset;
- it holds at least the episodes seen committed (``meta/info.json`` is polled every 20 ms while the
  collector runs; every read must parse) and every one of them is identical to the clean run's;

and the completed dataset is identical to the clean one: every data, video and metadata file
byte for byte, ``stats.json`` value for value and the run log's seeds. The full-disk case
(``full_disk_case``) fills a ``--disk-mb`` tmpfs mounted in a private mount namespace (``unshare``;
skipped where that is not allowed) during a ``--resume``, checks what is left, and completes it.
Collectors run as children of a forkserver that has imported the collector already, so that a
kill does not pay for the imports again.

Last printed line: ``{"kills": N, "loadable": N, "episodes_lost": 0, ...}``.
"""

import json
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import _paths  # noqa: F401,E402  (scripts/ on sys.path)
import _runtime_env  # noqa: E402  (before torch)

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
POLL_S = 0.02


@dataclass
class FaultArgs:
    kills: int = 30
    """SIGKILLs in all (half of fresh runs, half of resumes)."""
    episodes: int = 4
    """Episodes each dataset is completed to."""
    seed: int = 0
    """Seed of the kill delays (and of the first episode)."""
    disk_mb: float = 16.0
    """Size of the full-disk tmpfs (MB; 0: skip that case)."""
    jobs: int = 1
    """Chains run at the same time."""
    minutes: float | None = None
    """Time budget: start no new chain after this many minutes (None: no budget)."""
    work: Path | None = None
    """Scratch directory (default: a temporary one)."""
    collect_args: str = "--matcher pixel_ncc --num-distractors 0"
    """Extra collect_demos.py flags (cheap settings keep each run short)."""
    verbose: bool = False
    """Let third-party warnings and logs through."""


def parse_args(argv=None) -> FaultArgs:
    return _runtime_env.parse_cli(FaultArgs, __file__, args=argv, description=__doc__)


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


def run_collector(ctx, argv: list[str], root: Path, log: Path, kill: tuple[int, float] | None) -> dict:
    """Run one collection. ``kill = (m, delay)``: SIGKILL it ``delay`` s after it committed its m-th
    episode (m = 0: after its start); None: let it finish. Returns the exit code, whether it was
    killed, the most episodes seen committed, the torn ``info.json`` reads and timings."""
    process = ctx.Process(target=_collect, args=(argv, str(log)))
    start = time.perf_counter()
    process.start()
    initial = seen = _committed(root)
    torn, first_commit, killed = 0, None, False
    armed = start if kill is not None and kill[0] == 0 else None
    while process.is_alive():
        now = time.perf_counter()
        if armed is not None and now - armed >= kill[1]:
            process.kill()
            killed = True
            break
        try:
            committed = _committed(root)
        except (ValueError, KeyError):
            torn += 1
        else:
            if committed > seen:
                first_commit = first_commit or now - start
                seen = committed
                if kill is not None and armed is None and seen - initial >= kill[0]:
                    armed = now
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
def kill_chains(ctx, args, work: Path, clean: Path, timing: dict) -> dict:
    """Chains of (fresh run killed, resume killed, resume to completion) until ``args.kills`` kills,
    ``args.jobs`` chains at a time; chain i draws its delays from ``default_rng([seed, i])``."""
    base = ["--seed", str(args.seed), *args.collect_args.split()]
    per_episode = (timing["seconds"] - timing["first_commit"]) / max(1, args.episodes - 1)
    lock, results, chains, reserved = threading.Lock(), [], [], [0]

    def chain(index: int) -> None:
        rng, root = np.random.default_rng([args.seed, index]), work / f"chain{index:02d}"
        for _ in range(2):
            have = _committed(root)
            with lock:
                if have >= args.episodes or reserved[0] >= args.kills:
                    break
                reserved[0] += 1
            fresh = not root.exists()
            # after m of the episodes still to record: during start-up and the first episode (m = 0),
            # or at any moment of the episode after the m-th commit
            m = int(rng.integers(0, args.episodes - have))
            delay = float(rng.uniform(0.2, 1.0) * timing["first_commit"] if m == 0 else rng.uniform(0, per_episode))
            argv = [*base, "--root", str(root), "--episodes", str(args.episodes - have), *([] if fresh else ["--resume"])]
            seen = run_collector(ctx, argv, root, work / f"{root.name}.log", (m, delay))
            if not seen["killed"]:  # it finished before the kill: no fault injected
                if seen["exitcode"] != 0:
                    raise RuntimeError(f"a collector failed by itself (exit {seen['exitcode']}): see {root}.log")
                with lock:
                    reserved[0] -= 1
                continue
            result = dict(check_after_fault(root, clean, seen["seen"]), fresh=fresh, after_commits=m,
                          delay=round(delay, 2), seen=seen["seen"], torn=seen["torn"])
            with lock:
                results.append(result)
                print(f"kill {len(results)}/{args.kills} (chain {index}, {'fresh' if fresh else 'resumed'} run, "
                      f"{delay:.1f} s after its commit {m}): {result}", file=sys.stderr)
        identical = complete(ctx, base, root, work, args.episodes) and same_dataset(root, clean)
        with lock:
            chains.append(identical)
            print(f"chain {index}: completed by --resume, identical to the clean run: {identical}", file=sys.stderr)
        shutil.rmtree(root, ignore_errors=True)

    deadline = time.perf_counter() + 60 * args.minutes if args.minutes else float("inf")

    errors = []

    def worker(first: int) -> None:
        index = first
        try:
            while time.perf_counter() < deadline and not errors:
                with lock:
                    if reserved[0] >= args.kills:
                        return
                chain(index)
                index += args.jobs
        except Exception as error:  # noqa: BLE001 - re-raised by the main thread
            errors.append(error)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(args.jobs)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if errors:
        raise errors[0]
    return dict(kills=len(results), fresh_kills=sum(r["fresh"] for r in results),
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


def full_disk_case(ctx, args, work: Path, clean: Path, rng: np.random.Generator) -> dict:
    """A ``--resume`` that fills a small disk: a ``--disk-mb`` tmpfs, mounted in a private mount
    namespace and reached through ``/proc/<pid>/root``, holds a 1-episode dataset and a filler file
    that leaves a seeded 10-200 KB free (less than an episode needs); the resume must fail with a
    clear error and leave the dataset whole; with the filler removed, a further resume completes it."""
    prefix = mount_namespace_prefix()
    if prefix is None:
        return dict(skipped="cannot mount a tmpfs here (no unshare / mount permission)")
    mount = work / "small_disk"
    mount.mkdir()
    holder = subprocess.Popen([*prefix, "sh", "-c", f'mount -t tmpfs -o size={int(args.disk_mb * 1024)}k tmpfs '
                               f'"{mount}" && echo mounted && exec sleep 3600'], stdout=subprocess.PIPE, text=True)
    try:
        if holder.stdout.readline().strip() != "mounted":
            return dict(skipped="mounting the tmpfs failed")
        disk = Path(f"/proc/{holder.pid}/root") / mount.relative_to("/")
        root, base = disk / "demos", ["--seed", str(args.seed), *args.collect_args.split()]
        if run_collector(ctx, [*base, "--root", str(root), "--episodes", "1"], root, work / "disk.log", None)["exitcode"]:
            raise RuntimeError(f"the first episode on the small disk failed: see {work / 'disk.log'}")
        free = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
        headroom = int(rng.uniform(0.01, 0.2) * 2**20)
        with open(disk / "filler", "wb") as filler:
            filler.write(b"\0" * max(0, free - headroom))
        seen = run_collector(ctx, [*base, "--root", str(root), "--episodes", str(args.episodes - 1), "--resume"], root,
                             work / "disk.log", None)
        lines = (work / "disk.log").read_text().strip().splitlines()
        error = next((json.loads(line)["error"] for line in reversed(lines) if line.startswith("{")), None)
        refused = next((line for line in reversed(lines) if line.startswith("collect_demos: ")), None)
        check = check_after_fault(root, clean, max(1, seen["seen"]))
        (disk / "filler").unlink()
        completed = complete(ctx, base, root, work, args.episodes) and same_dataset(root, clean)
        if not completed:  # keep it for a look: the tmpfs goes away with the namespace
            shutil.copytree(root, work / "disk_full_dataset")
        return dict(disk_mb=args.disk_mb, free_kb=headroom // 1024, exitcode=seen["exitcode"], error=error or refused,
                    committed=check["episodes"], loadable=check["loadable"], episodes_lost=check["lost"],
                    identical_after_fault=check["identical"],
                    completed_identical=completed)
    finally:
        holder.kill()
        holder.wait()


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
    summary = kill_chains(ctx, args, work, clean, timing)
    summary["disk_full"] = (full_disk_case(ctx, args, work, clean, np.random.default_rng([args.seed, 10**6]))
                            if args.disk_mb > 0
                            else dict(skipped="--disk-mb 0"))
    summary |= dict(episodes=args.episodes, clean_run_s=round(timing["seconds"], 1),
                    seconds=round(time.perf_counter() - start, 1), work=str(work))
    return summary


def main(argv=None) -> dict:
    summary = run(parse_args(argv))
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
