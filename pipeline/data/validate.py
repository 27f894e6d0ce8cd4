"""Checking a LeRobot v3 dataset against its own metadata, and repairing it to its last complete episode.

``check_dataset`` reads every parquet footer and the frame columns ``episode_index`` / ``index``,
and opens every referenced video; it finds the longest prefix of episodes 0..k-1 that are complete
(a metadata row, exactly ``length`` frames with the right global indices in a readable data file,
videos that exist and are long enough) and lists every other inconsistency (``meta/info.json``
counts, unreadable files, frames or metadata rows of incomplete episodes, left-over videos).

``repair_dataset`` rewrites the dataset to hold exactly those k episodes (filtering the files that
mix kept and dropped episodes, recomputing ``info.json`` counts and ``stats.json`` from the kept
episodes' own statistics) in a staging copy, swaps it in atomically (``staging.exchange``) and keeps
the damaged original next to it as hard links. A dataset whose ``meta/info.json`` is unreadable, or
that has no complete episode, cannot be repaired.
"""

import json
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import av
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.data.staging import clone_tree, exchange

logger = logging.getLogger(__name__)

INFO_PATH = Path("meta") / "info.json"
STATS_PATH = Path("meta") / "stats.json"
TASKS_PATH = Path("meta") / "tasks.parquet"
EPISODES_DIR = Path("meta") / "episodes"
RUNS_LOG = "collect_runs.json"
"""The collection run log kept next to the data (``DemoWriter``): one entry per run."""


REPAIR_COMMAND = "python scripts/repair_dataset.py {root}"
"""The command line that repairs the dataset at ``root`` (``repair_dataset``, under its lock)."""


class DatasetDamagedError(ValueError):
    """The dataset is inconsistent and cannot be repaired automatically."""


class DatasetNotIntactError(ValueError):
    """A dataset about to be read is inconsistent with its own metadata (``require_intact``)."""


@dataclass
class DatasetCheck:
    root: Path
    claimed_episodes: int = 0
    """Episodes ``meta/info.json`` claims."""
    complete_episodes: int = 0
    """Length k of the longest prefix 0..k-1 of complete, consistent episodes."""
    complete_frames: int = 0
    problems: list[str] = field(default_factory=list)
    fatal: str | None = None
    """Why the dataset cannot be repaired (None if it can)."""
    unreadable: list[Path] = field(default_factory=list)
    stray_videos: list[Path] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.fatal is None and not self.problems

    def describe(self) -> str:
        if self.ok:
            return f"{self.root}: consistent, {self.complete_episodes} episodes, {self.complete_frames} frames"
        lines = ([self.fatal] if self.fatal else []) + self.problems
        return "\n  ".join([f"{self.root}:"] + lines)


def require_intact(root: str | Path) -> DatasetCheck:
    """``check_dataset(root)`` if the dataset is consistent; else ``DatasetNotIntactError`` in one
    line: the first problem, their count and the command that repairs it (or, where nothing can be
    kept, that it must be recorded again)."""
    check = check_dataset(root)
    if check.ok:
        return check
    if check.fatal:
        fix = f"it cannot be repaired: {check.fatal}"
    else:
        fix = (f"repair it to its {check.complete_episodes} complete episodes with: "
               + REPAIR_COMMAND.format(root=root))
    count = len(check.problems) + bool(check.fatal)
    raise DatasetNotIntactError(f"{root} is damaged ({(check.fatal or check.problems[0]).rstrip('.')}; "
                                f"{count} problem{'s' * (count > 1)} in all); {fix}")


def _read(path: Path, columns: list[str] | None = None) -> pa.Table | None:
    try:
        return pq.read_table(path, columns=columns)
    except Exception:  # noqa: BLE001 - pyarrow raises ArrowInvalid / OSError / ... for a damaged file
        return None


def _video_duration(path: Path) -> float | None:
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            if stream.duration is not None:
                return float(stream.duration * stream.time_base)
            return float(container.duration / av.time_base)
    except Exception:  # noqa: BLE001 - a truncated mp4 fails in many ways
        return None


def check_dataset(root: str | Path) -> DatasetCheck:
    """Check the dataset at ``root`` (see the module docstring); never modifies anything."""
    root = Path(root)
    check = DatasetCheck(root)
    try:
        info = json.loads((root / INFO_PATH).read_text())
        check.claimed_episodes = int(info["total_episodes"])
    except (OSError, ValueError, KeyError, TypeError) as error:
        check.fatal = (f"{INFO_PATH} is missing or unreadable ({type(error).__name__}: {error}); the schema "
                       "cannot be recovered. Record a new dataset (--overwrite, or another --root).")
        return check
    fps = float(info["fps"])
    video_keys = [k for k, ft in info["features"].items() if ft["dtype"] == "video"]

    rows: dict[int, dict] = {}
    meta_files = sorted((root / EPISODES_DIR).glob("*/*.parquet"))
    for path in meta_files:
        table = _read(path)
        if table is None:
            check.unreadable.append(path)
            continue
        for row in table.drop_columns([c for c in table.column_names if c.startswith("stats/")]).to_pylist():
            if row["episode_index"] in rows:
                check.problems.append(f"episode {row['episode_index']} has two metadata rows")
            rows[row["episode_index"]] = row

    data_files = sorted((root / "data").glob("*/*.parquet"))
    frames: dict[Path, pa.Table] = {}
    for path in data_files:
        table = _read(path, ["episode_index", "index"])
        if table is None:
            check.unreadable.append(path)
        else:
            frames[path] = table

    referenced_videos, durations = set(), {}
    expected_from = 0
    for k in range(len(rows) + 1):
        row = rows.get(k)
        if row is None:
            break
        reason = _episode_problem(root, info, row, expected_from, frames, video_keys, durations, fps,
                                  referenced_videos)
        if reason:
            check.problems.append(f"episode {k}: {reason}")
            break
        check.complete_episodes, expected_from = k + 1, row["dataset_to_index"]
    check.complete_frames = expected_from
    k = check.complete_episodes

    for path in check.unreadable:
        check.problems.append(f"{path.relative_to(root)}: unreadable (no parquet footer: its writer was "
                              "killed or the disk was full)")
    if check.claimed_episodes != k or int(info.get("total_frames", -1)) != expected_from:
        check.problems.append(f"{INFO_PATH} claims {check.claimed_episodes} episodes / {info.get('total_frames')} "
                              f"frames; {k} episodes / {expected_from} frames are complete")
    extra_rows = sorted(i for i in rows if i >= k)
    if extra_rows:
        check.problems.append(f"{EPISODES_DIR}: metadata of incomplete episodes {_ranges(extra_rows)}")
    for path, table in frames.items():
        episodes = pc.unique(table["episode_index"]).to_pylist()
        extra = sorted(e for e in episodes if e >= k)
        if extra:
            check.problems.append(f"{path.relative_to(root)}: frames of incomplete episodes {_ranges(extra)}")
    for path in sorted((root / "videos").glob("*/*/*.mp4")):
        if path not in referenced_videos:
            check.stray_videos.append(path)
            check.problems.append(f"{path.relative_to(root)}: video of no complete episode")
    if (root / TASKS_PATH).exists() or k:
        if _read(root / TASKS_PATH) is None:
            check.problems.append(f"{TASKS_PATH}: missing or unreadable")
    try:
        json.loads((root / STATS_PATH).read_text())
    except (OSError, ValueError):
        if k:
            check.problems.append(f"{STATS_PATH}: missing or unreadable")
    if k == 0 and check.problems:
        check.fatal = ("no episode is complete, so there is nothing to keep. Record a new dataset "
                       "(--overwrite, or another --root).")
    return check


def _episode_problem(root, info, row, expected_from, frames, video_keys, durations, fps, referenced) -> str | None:
    k, length = row["episode_index"], row["length"]
    if row["dataset_from_index"] != expected_from or row["dataset_to_index"] - expected_from != length:
        return (f"frame range [{row['dataset_from_index']}, {row['dataset_to_index']}) does not follow the "
                f"previous episode (expected to start at {expected_from} and hold {length} frames)")
    path = root / info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
    table = frames.get(path)
    if table is None:
        return f"its data file {path.relative_to(root)} is missing or unreadable"
    index = table.filter(pc.equal(table["episode_index"], k))["index"]
    if len(index) != length or (length and (pc.min(index).as_py() != expected_from
                                            or pc.max(index).as_py() != expected_from + length - 1)):
        return f"{path.relative_to(root)} does not hold its {length} frames [{expected_from}, {expected_from + length})"
    for key in video_keys:
        video = root / info["video_path"].format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                                 file_index=row[f"videos/{key}/file_index"])
        if video not in durations:
            durations[video] = _video_duration(video) if video.is_file() else None
        if durations[video] is None:
            return f"its video {video.relative_to(root)} is missing or unreadable"
        if durations[video] + 1.0 / fps < row[f"videos/{key}/to_timestamp"]:
            return (f"its video {video.relative_to(root)} ends at {durations[video]:.2f} s, before the episode's "
                    f"end at {row[f'videos/{key}/to_timestamp']:.2f} s")
        referenced.add(video)
    return None


def _ranges(indices: list[int]) -> str:
    return f"{indices[0]}-{indices[-1]}" if len(indices) > 1 else str(indices[0])


def repair_dataset(root: str | Path, check: DatasetCheck) -> str:
    """Rewrite ``root`` to its ``check.complete_episodes`` complete episodes (atomically) and return a
    description of what was dropped and where the original was kept. Raises ``DatasetDamagedError``
    if the dataset cannot be repaired."""
    root = Path(root)
    if check.fatal:
        raise DatasetDamagedError(f"cannot repair {check.describe()}")
    k = check.complete_episodes
    staging = root.parent / f".{root.name}.repair"
    if staging.exists():
        shutil.rmtree(staging)
    clone_tree(root, staging)
    for directory in ("data", EPISODES_DIR):
        for path in sorted((staging / directory).glob("*/*.parquet")):
            _keep_episodes(path, k)
    for path in check.stray_videos:
        (staging / path.relative_to(root)).unlink()

    info = json.loads((staging / INFO_PATH).read_text())
    episodes = _episode_rows(staging)
    tasks = _read(staging / TASKS_PATH)
    if tasks is None:
        names = list(dict.fromkeys(t for row in episodes for t in row["tasks"]))
        pd.DataFrame({"task_index": range(len(names))}, index=pd.Index(names, name="task")).to_parquet(
            staging / TASKS_PATH)
        tasks = _read(staging / TASKS_PATH)
    info.update(total_episodes=k, total_frames=check.complete_frames, total_tasks=tasks.num_rows,
                splits={"train": f"0:{k}"})
    (staging / INFO_PATH).write_text(json.dumps(info, indent=4))
    _write_stats(staging, episodes)
    dropped = list(range(k, max(check.claimed_episodes, k)))
    _trim_run_log(staging, k, dropped, check.problems)

    exchange(staging, root)
    backup = root.parent / f".{root.name}.before-repair-{time.strftime('%Y%m%d-%H%M%S')}"
    staging.rename(backup)
    dropped_text = f"dropped episodes {_ranges(dropped)}" if dropped else "dropped no complete episode"
    return (f"repaired {root}: kept episodes 0-{k - 1} ({check.complete_frames} frames), {dropped_text} and "
            f"the files of incomplete episodes; problems found:\n  " + "\n  ".join(check.problems)
            + f"\nThe dataset as it was is kept (as hard links) in {backup}; delete it once satisfied.")


def _keep_episodes(path: Path, k: int) -> None:
    table = _read(path)
    if table is None:
        path.unlink()
        return
    kept = table.filter(pc.less(table["episode_index"], k))
    if kept.num_rows == table.num_rows:
        return
    path.unlink()  # a hard link to the original: write a new file instead of modifying it
    if kept.num_rows:
        pq.write_table(kept, path, compression="snappy")


def _episode_rows(root: Path) -> list[dict]:
    rows = []
    for path in sorted((root / EPISODES_DIR).glob("*/*.parquet")):
        rows += pq.read_table(path).to_pylist()
    return sorted(rows, key=lambda row: row["episode_index"])


def _write_stats(root: Path, episodes: list[dict]) -> None:
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.io_utils import cast_stats_to_numpy, write_stats
    from lerobot.utils.utils import unflatten_dict

    per_episode = [cast_stats_to_numpy(unflatten_dict({k[len("stats/"):]: v for k, v in row.items()
                                                       if k.startswith("stats/") and v is not None}))
                   for row in episodes]
    write_stats(aggregate_stats(per_episode), root)


def _trim_run_log(root: Path, k: int, dropped: list[int], problems: list[str]) -> None:
    """Drop the seeds of dropped episodes from the run log and record the repair in it."""
    path = root / RUNS_LOG
    runs = json.loads(path.read_text()) if path.exists() else []
    for run in runs:
        if "first_episode" in run:
            run["seeds"] = run["seeds"][:max(0, k - run["first_episode"])]
    runs.append(dict(repaired=time.strftime("%Y-%m-%dT%H:%M:%S"), kept_episodes=k, dropped_episodes=dropped,
                     problems=problems))
    path.unlink(missing_ok=True)
    path.write_text(json.dumps(runs, indent=2))


def parquet_bytes(root) -> bytes:
    """The bytes of a dataset's ``data/`` parquet files, in path order: equal for two datasets
    holding the same frames written the same way (used to compare local, parallel and Ray runs)."""
    return b"".join(p.read_bytes() for p in sorted((Path(root) / "data").rglob("*.parquet")))
