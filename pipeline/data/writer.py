"""Writing demonstrations into a LeRobot v3 dataset, one atomic commit per episode.

::

    with DemoWriter(root, num_axes=2, resume=args.resume, overwrite=args.overwrite,
                    settings=config.data_settings()) as writer:
        for episode in ...:
            for step in ...:
                writer.add_frame(image=..., goal_image=..., state=..., truth=..., action=...,
                                 reward=r, done=d, truncated=tr, success=s)
            writer.end_episode(seed=seed)   # encodes the video, writes the files, commits
    # leaving the block always discards an unfinished episode

**Crash safety** (docs/design.md, "Crash safety"). lerobot writes into a staging directory
``<parent>/.<name>.staging``, never into ``root``. The staging directory is a copy of the
committed dataset made of hard links (``staging.clone_tree``: no data is copied). Every episode
goes into its own new files (the data parquet, the video and the episode-metadata parquet; the
file-size limits are set so that lerobot starts new files for every episode) whose writers are
closed, footers written, before the commit; ``meta/info.json``, ``meta/stats.json``,
``meta/tasks.parquet`` and the run log are private copies in the staging directory. The commit
swaps the staging directory and ``root`` in one atomic ``renameat2(RENAME_EXCHANGE)``, so ``root``
is at every instant the dataset before an episode or the dataset after it: a SIGKILL, a full disk
or a power loss (files are fsynced before the swap) loses at most the episode in flight. A new
dataset appears at ``root`` with its first episode; ``overwrite`` replaces the old one only then.

**Opening** (in the constructor, before any simulation starts; "nothing was changed" on every
error):

- ``root`` is a file: ``NotADirectoryError``.
- ``root`` absent: a new dataset is created (also with ``resume``).
- ``root`` present and neither flag: ``FileExistsError`` naming both flags.
- another process holds the root (``lock.DatasetLock``, taken after the checks above, before
  anything else, and held until ``close()``): ``DatasetLockedError`` naming it (pid, start time,
  command line).
- ``overwrite``: the existing dataset is replaced by the new one at its first commit. Only a
  LeRobot dataset (``meta/info.json``) or an empty directory is ever replaced.
- ``resume``: new episodes are appended. Before anything is opened: the schema (fps and every
  feature's dtype, shape and names) must match (``SchemaMismatchError``), the data-defining
  ``settings`` must match the ones the dataset was recorded with (``SettingsMismatchError``), and
  the dataset is checked against its own metadata (``validate.check_dataset``). A damaged dataset
  (written by an older writer that was killed, or changed by hand) is repaired to its last
  complete episode (``validate.repair_dataset``: ``repair_report`` says what was dropped) or, if
  that is impossible, refused with ``DatasetDamagedError``.

**Run log**: ``<root>/collect_runs.json`` holds one entry per run: ``run_info``, ``settings``, the
first episode index and the seeds of the episodes actually committed (updated within each
commit, so it always agrees with the data).

**Closing**: ``close()`` (idempotent; ``__exit__`` calls it on every exit path, including
``KeyboardInterrupt``) drops the unfinished episode and the staging directory, then the lock. A Ctrl-C that
arrives while ``end_episode`` is saving is held back until the episode is committed.
"""

import json
import logging
import os
import shutil
import signal
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from lerobot.datasets.io_utils import load_stats
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from pipeline.data.schema import (DEFAULT_TASK, FPS, GOAL_IMAGE_KEY, IMAGE_KEY, ROBOT_TYPE, TRUTH_KEY,
                                  legacy_schema_problem, servo_features)
from pipeline.data.lock import DatasetLock
from pipeline.data.staging import check_exchange_supported, clone_tree, exchange, fsync_tree, sync_tree
from pipeline.data.validate import INFO_PATH, RUNS_LOG, DatasetDamagedError, check_dataset, repair_dataset

logger = logging.getLogger(__name__)

ONE_FILE_PER_EPISODE_MB = 1e-6
"""lerobot's data / video file-size limits (MB) while recording: below any file, so every episode
starts new files and no committed file is ever opened for writing again."""


class SchemaMismatchError(ValueError):
    """``resume`` was asked for on a dataset whose schema differs from the declared one."""


class SettingsMismatchError(ValueError):
    """``resume`` was asked for with data-defining settings other than the dataset's."""


def settings_differences(recorded: dict, requested: dict) -> list[str]:
    """Settings of ``requested`` whose value differs from ``recorded`` (keys missing there are not compared)."""
    return [f"{key}: dataset {recorded[key]!r}, requested {value!r}"
            for key, value in requested.items() if key in recorded and recorded[key] != value]


def schema_differences(existing_info: dict, features: dict[str, dict], fps: int) -> list[str]:
    """Human-readable differences between an existing ``info.json`` dict and a declared schema.

    Compares fps and, for each declared feature and each user feature of the existing dataset,
    its dtype, shape and names (lerobot's own columns such as ``index`` are ignored)."""
    differences = []
    if existing_info.get("fps") != fps:
        differences.append(f"fps: existing {existing_info.get('fps')}, requested {fps}")
    existing = {k: v for k, v in existing_info.get("features", {}).items() if k not in _LEROBOT_COLUMNS}
    for key in sorted(set(existing) | set(features)):
        if key not in features:
            differences.append(f"{key}: only in the existing dataset")
            continue
        if key not in existing:
            differences.append(f"{key}: not in the existing dataset")
            continue
        for field in ("dtype", "shape", "names"):
            old, new = existing[key].get(field), features[key].get(field)
            if field == "shape":
                old, new = tuple(old or ()), tuple(new or ())
            if old != new:
                differences.append(f"{key}: {field} existing {old}, requested {new}")
    return differences


_LEROBOT_COLUMNS = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


@contextmanager
def _sigint_deferred():
    """Hold back SIGINT (Ctrl-C) for the duration of the block, then deliver it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if received:
            raise KeyboardInterrupt


class DemoWriter:
    """A LeRobot v3 dataset of UR5eVisualServo-v1 demonstrations, opened for appending episodes.

    Args:
        root: dataset directory (e.g. ``datasets/<name>``).
        repo_id: LeRobot repo id stored in the metadata; default ``local/<root name>``.
        num_axes: action dimension, 2 (v_x, v_y) or 3 (v_x, v_y, v_z).
        state_names: names of the ``observation.state`` entries; default
            ``(e_x, e_y, gamma, a_prev_x, a_prev_y[, a_prev_z])``.
        fps: control rate (Hz).
        task: the one-line task description stored with every frame.
        resume: append to an existing dataset of the same schema and settings.
        overwrite: replace an existing dataset at ``root`` with a new one.
        settings: what defines the meaning of a frame beyond the schema (matcher, noise, scene
            options, control mode...): recorded in the run log, and on ``resume`` compared with
            the dataset's.
        run_info: anything else to record in this run's run-log entry (e.g. the command line).
        **create_kwargs: passed to ``LeRobotDataset.create`` / ``resume`` (e.g. ``rgb_encoder``,
            ``image_writer_threads``, ``streaming_encoding``; ``batch_encoding_size`` must stay 1,
            since a commit needs the episode's video).
    """

    def __init__(self, root: str | Path, repo_id: str | None = None, *, num_axes: int = 2,
                 state_names: list[str] | None = None, fps: int = FPS, task: str = DEFAULT_TASK,
                 resume: bool = False, overwrite: bool = False, settings: dict | None = None,
                 run_info: dict | None = None, **create_kwargs):
        if resume and overwrite:
            raise ValueError("resume and overwrite exclude each other: resume appends episodes, "
                             "overwrite deletes the existing dataset")
        if create_kwargs.get("batch_encoding_size", 1) != 1:
            raise ValueError("batch_encoding_size must be 1: an episode is committed with its video")
        self.root = Path(root)
        self.staging = self.root.parent / f".{self.root.name}.staging"
        self.repo_id = repo_id or f"local/{self.root.name}"
        self.features = servo_features(num_axes, state_names)
        self.fps = fps
        self.task = task
        self.settings = dict(settings or {})
        self.repair_report: str | None = None
        """What ``resume`` repaired (None if the dataset was consistent)."""
        self._closed = False
        self._replace = False
        self._previous_runs: list[dict] = []
        self._run = dict(run_info or {}, settings=self.settings, started=time.strftime("%Y-%m-%dT%H:%M:%S"),
                         first_episode=None, seeds=[])
        self._lock: DatasetLock | None = None
        try:
            self.dataset = self._open(resume, overwrite, create_kwargs)
        except BaseException:
            if self._lock is not None:
                self._lock.release()
            raise
        self.episodes_written = 0
        """Episodes committed by this writer (the dataset may hold more when resumed)."""

    # ------------------------------------------------------------------ opening
    def _open(self, resume: bool, overwrite: bool, create_kwargs: dict) -> LeRobotDataset:
        info_path = self.root / INFO_PATH
        if self.root.exists() and not self.root.is_dir():
            raise NotADirectoryError(f"{self.root} is a file, not a dataset directory. Pass a directory as the root "
                                     "(a new one, or an existing dataset with --resume). Nothing was changed.")
        if self.root.exists():
            is_dataset = info_path.is_file()
            if not (resume or overwrite):
                what = "a LeRobot dataset" if is_dataset else "a directory that is not a LeRobot dataset"
                raise FileExistsError(
                    f"{self.root} already exists ({what}). Pass resume=True (--resume) to append episodes "
                    "to it, or overwrite=True (--overwrite) to delete it and record a new dataset.")
            if not is_dataset and any(self.root.iterdir()):
                raise FileExistsError(f"{self.root} exists and is not a LeRobot dataset (no {INFO_PATH}); "
                                      "refusing to resume into or delete it. Choose another root.")
        self._lock = DatasetLock(self.root)  # creates the parent directory
        check_exchange_supported(self.root.parent)
        if self.root.exists() and resume and info_path.is_file():
            return self._resume(create_kwargs)
        self._discard_staging()
        if self.root.exists():
            if info_path.is_file():
                logger.warning("overwrite: the dataset at %s is replaced when the first episode is committed",
                               self.root)
                self._replace = True
            else:
                self.root.rmdir()  # an empty directory: the first commit puts the dataset there
        dataset = LeRobotDataset.create(self.repo_id, fps=self.fps, features=self.features, root=self.staging,
                                        robot_type=ROBOT_TYPE, use_videos=True, **create_kwargs)
        return self._one_file_per_episode(dataset)

    def _resume(self, create_kwargs: dict) -> LeRobotDataset:
        check = check_dataset(self.root)
        if check.fatal:
            raise DatasetDamagedError(f"cannot resume {check.describe()}")
        info = json.loads((self.root / INFO_PATH).read_text())
        if legacy := legacy_schema_problem(self.root, info.get("features", {}), self.settings.get("variant", "default")):
            raise SchemaMismatchError(f"cannot resume: {legacy}. Nothing was changed.")
        differences = schema_differences(info, self.features, self.fps)
        if differences:
            raise SchemaMismatchError(
                f"cannot resume {self.root}: its schema differs from the requested one:\n  "
                + "\n  ".join(differences)
                + "\nNothing was changed. Record into a new root, or pass --overwrite to replace it.")
        runs_path = self.root / RUNS_LOG
        self._previous_runs = json.loads(runs_path.read_text()) if runs_path.is_file() else []
        self._check_settings()
        if not check.ok:
            self.repair_report = repair_dataset(self.root, check)
            logger.warning(self.repair_report)
            self._previous_runs = json.loads(runs_path.read_text())
        self._discard_staging()
        clone_tree(self.root, self.staging)
        dataset = LeRobotDataset.resume(self.repo_id, root=self.staging, **create_kwargs)
        logger.info("resuming %s: %d episodes, %d frames", self.root, dataset.num_episodes, dataset.num_frames)
        return self._one_file_per_episode(dataset)

    def _check_settings(self) -> None:
        recorded = next((run.get("settings", run.get("config")) for run in reversed(self._previous_runs)
                         if "settings" in run or "config" in run), None)
        if recorded is None:
            if self.settings:
                logger.warning("%s records no settings: cannot check that %s match its episodes", self.root,
                               self.settings)
            return
        differences = settings_differences(recorded, self.settings)
        if differences:
            raise SettingsMismatchError(
                f"cannot resume {self.root}: its episodes were recorded with other settings:\n  "
                + "\n  ".join(differences)
                + "\nNothing was changed. Resume with the dataset's settings, or record into another root.")
        unrecorded = sorted(set(self.settings) - set(recorded))
        if unrecorded:
            logger.warning("%s does not record %s: assuming its episodes used %s", self.root, unrecorded,
                           {k: self.settings[k] for k in unrecorded})

    def _one_file_per_episode(self, dataset: LeRobotDataset) -> LeRobotDataset:
        dataset.meta.info.data_files_size_in_mb = ONE_FILE_PER_EPISODE_MB
        dataset.meta.info.video_files_size_in_mb = ONE_FILE_PER_EPISODE_MB
        return dataset

    def _discard_staging(self) -> None:
        """Remove a staging directory (never a committed dataset: the episode in flight when a writer died)."""
        if self.staging.exists():
            shutil.rmtree(self.staging)

    @property
    def recorded_seeds(self) -> set[int]:
        """Seeds of the episodes the run log says are in the dataset (this run's included)."""
        return {seed for run in (*self._previous_runs, self._run) if "first_episode" in run for seed in run["seeds"]}

    # ------------------------------------------------------------------ writing
    @property
    def num_episodes(self) -> int:
        """Episodes in the dataset (earlier runs included), not counting the unfinished one."""
        return self.dataset.meta.total_episodes

    @property
    def num_frames(self) -> int:
        return self.dataset.meta.total_frames

    @property
    def pending_frames(self) -> int:
        """Frames buffered for the unfinished episode."""
        buffer = self.dataset.writer.episode_buffer
        return 0 if buffer is None else buffer.get("size", 0)  # a failed save leaves a buffer without "size"

    def add_frame(self, *, image: np.ndarray, goal_image: np.ndarray, state, truth, action, reward: float,
                  done: bool, truncated: bool, success: bool) -> None:
        """Buffer one control step of the current episode.

        Args:
            image: (H, W, 3) uint8 wrist image observed before the action.
            goal_image: (H, W, 3) uint8 goal image of the episode (``schema.goal_image_from_obs``).
            state: policy state s(t), shape ``(len(state_names),)``.
            truth: (11,) privileged truth (``schema.truth_from_obs``).
            action: (num_axes,) action a(t) to record (the clean expert action when recording
                with DART noise).
            reward, done, truncated, success: what ``env.step(action)`` returned; ``done`` is
                ``terminated or truncated``.
        """
        self._check_open()
        self.dataset.add_frame({
            IMAGE_KEY: np.asarray(image, dtype=np.uint8),
            GOAL_IMAGE_KEY: np.asarray(goal_image, dtype=np.uint8),
            "observation.state": self._vector("observation.state", state),
            TRUTH_KEY: self._vector(TRUTH_KEY, truth),
            "action": self._vector("action", action),
            "next.reward": np.array([reward], dtype=np.float32),
            "next.done": np.array([bool(done)]),
            "next.truncated": np.array([bool(truncated)]),
            "next.success": np.array([bool(success)]),
            "task": self.task,
        })

    def end_episode(self, seed: int | None = None) -> None:
        """Save the buffered frames as one episode (video encoding happens here) and commit it;
        ``seed`` (the episode's seed) goes into the run log."""
        self._check_open()
        if self.pending_frames == 0:
            raise RuntimeError("end_episode() with no frames: call add_frame() first")
        with _sigint_deferred():
            self.dataset.save_episode()
            self.dataset.writer.close_writer()  # the data parquet's footer
            self.dataset.meta._close_writer()  # the episode-metadata parquet's footer (lerobot 0.6.1)
            # aggregate the next episode's statistics from what stats.json holds, as a resumed run does
            # (not from lerobot's float32 arrays), so a resumed dataset's stats.json equals a clean one's
            self.dataset.meta.stats = load_stats(self.staging)
            if self._run["first_episode"] is None:
                self._run["first_episode"] = self.num_episodes - 1
            if seed is not None:
                self._run["seeds"].append(int(seed))
            (self.staging / RUNS_LOG).write_text(json.dumps([*self._previous_runs, self._run], indent=2))
            self._commit()
            self.episodes_written += 1
            self._prepare_next_staging()

    def _commit(self) -> None:
        """Swap the staging directory (the dataset with the new episode) in at ``root``."""
        shutil.rmtree(self.staging / "images", ignore_errors=True)  # the saved episode's emptied frame folders
        fsync_tree(self.staging)
        if self.root.exists():
            exchange(self.staging, self.root)  # root: the new state; staging: the previous one
        else:
            os.rename(self.staging, self.root)

    def _prepare_next_staging(self) -> None:
        if self._replace or not self.staging.exists():
            self._discard_staging()  # with overwrite: the replaced dataset
            self._replace = False
            clone_tree(self.root, self.staging)
        else:
            sync_tree(self.root, self.staging)

    def discard_episode(self) -> None:
        """Drop the unfinished episode's frames (and their temporary images)."""
        self._check_open()
        if self.pending_frames:
            self.dataset.clear_episode_buffer(delete_images=True)

    def close(self) -> None:
        """Discard the unfinished episode and the staging directory (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.pending_frames:
                logger.warning("discarding an unfinished episode of %d frames", self.pending_frames)
        finally:
            with _sigint_deferred():
                try:  # stops lerobot's image writer; every committed episode's files are already closed
                    self.dataset.finalize()
                except Exception as error:  # noqa: BLE001 - e.g. a full disk: only the staging copy is affected
                    logger.warning("finalizing the staging copy failed (%s); the committed dataset is intact", error)
                try:
                    self._discard_staging()
                finally:
                    self._lock.release()

    def __enter__(self) -> "DemoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    # ------------------------------------------------------------------ helpers
    def _check_open(self):
        if self._closed:
            raise RuntimeError(f"the writer of {self.root} is closed")

    def _vector(self, key: str, value) -> np.ndarray:
        if hasattr(value, "detach"):
            value = value.detach().cpu().numpy()
        array = np.asarray(value, dtype=np.float32).reshape(-1)
        expected = self.features[key]["shape"]
        if array.shape != expected:
            raise ValueError(f"{key} has {array.size} entries, the schema expects {expected[0]} "
                             f"({self.features[key]['names']})")
        return array
