"""The LeRobot v3 demo writer: schema, lifecycle (create / refuse / resume / overwrite / interrupt), viz."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # before lerobot / huggingface_hub read it

import hashlib
import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from rerun.experimental import RrdReader

import tasks
from pipeline.data import (DEFAULT_TASK, GOAL_IMAGE_KEY, IMAGE_KEY, DatasetDamagedError, DatasetLockedError,
                           DemoWriter, SchemaMismatchError, SettingsMismatchError, check_dataset, goal_image_from_obs,
                           servo_features, truth_from_obs, wrist_image_from_obs)

STEPS = 15


@pytest.fixture(scope="module")
def episodes():
    """Two 15-step episodes of the P controller on the true error, as DemoWriter.add_frame kwargs.

    The state is a stand-in for the matcher state: (true error, score 0, previous action)."""
    env = gym.make(tasks.ENV_ID)
    recorded = []
    for seed in (0, 1):
        obs, _ = env.reset(seed=seed)
        previous = np.zeros(2, np.float32)
        frames = []
        for t in range(STEPS):
            error = obs["extra"]["true_error"][0].numpy()
            action = np.clip(3 * error, -1, 1).astype(np.float32)
            frame = dict(image=wrist_image_from_obs(obs), goal_image=goal_image_from_obs(obs),
                         state=np.r_[error, 0.0, previous], truth=truth_from_obs(obs), action=action)
            obs, reward, terminated, truncated, info = env.step(action[None])
            truncated = bool(truncated[0]) or t == STEPS - 1  # the recording is cut after STEPS steps
            frames.append(dict(frame, reward=float(reward[0]), done=bool(terminated[0]) or truncated,
                               truncated=truncated, success=bool(info["success"][0])))
            previous = action
        recorded.append(frames)
    env.close()
    return recorded


def write(root: Path, episodes, **kwargs) -> None:
    with DemoWriter(root, **kwargs) as writer:
        for frames in episodes:
            for frame in frames:
                writer.add_frame(**frame)
            writer.end_episode()


def tree_digest(root: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*")):
        digest.update(str(path.relative_to(root)).encode())
        if path.is_file():
            digest.update(path.read_bytes())
    return digest.hexdigest()


def load(root: Path) -> LeRobotDataset:
    return LeRobotDataset(f"local/{root.name}", root=root)


@pytest.fixture(scope="module")
def written(tmp_path_factory, episodes) -> Path:
    """A finished 2-episode dataset; tests that modify it work on a copy."""
    root = tmp_path_factory.mktemp("written") / "demos"
    write(root, episodes)
    return root


def copy_of(root: Path, tmp_path: Path) -> Path:
    target = tmp_path / root.name
    shutil.copytree(root, target)
    return target


def test_dataset_loads_with_declared_features_and_frames(written, episodes):
    dataset = load(written)
    declared = servo_features(2)
    for key, feature in declared.items():
        assert dataset.features[key]["dtype"] == feature["dtype"]
        assert tuple(dataset.features[key]["shape"]) == feature["shape"]
        assert dataset.features[key]["names"] == feature["names"]
    assert dataset.fps == 10
    assert dataset.num_episodes == 2 and dataset.num_frames == 2 * STEPS
    assert [int(n) for n in dataset.meta.episodes["length"]] == [STEPS, STEPS]

    item = dataset[STEPS + 3]  # episode 1, frame 3
    frame = episodes[1][3]
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == 3
    assert item[IMAGE_KEY].shape == (3, 256, 256)
    image = (item[IMAGE_KEY].permute(1, 2, 0).numpy() * 255).astype(np.float32)
    assert np.abs(image - frame["image"]).mean() < 8.0  # lossy video, same picture
    np.testing.assert_allclose(item["observation.state"].numpy(), frame["state"], atol=1e-6)
    np.testing.assert_allclose(item["truth.state"].numpy(), frame["truth"], atol=1e-6)
    np.testing.assert_allclose(item["action"].numpy(), frame["action"], atol=1e-6)
    assert float(item["next.reward"]) == frame["reward"]
    assert item["task"] == DEFAULT_TASK
    last = dataset[STEPS - 1]
    assert bool(last["next.done"]) and bool(last["next.truncated"])


def test_existing_dataset_is_refused_without_a_flag(written):
    before = tree_digest(written)
    with pytest.raises(FileExistsError, match="--resume.*--overwrite"):
        DemoWriter(written)
    with pytest.raises(ValueError, match="exclude"):
        DemoWriter(written, resume=True, overwrite=True)
    assert tree_digest(written) == before


def test_resume_with_another_schema_fails_and_changes_nothing(written):
    before = tree_digest(written)
    with pytest.raises(SchemaMismatchError) as error:
        DemoWriter(written, num_axes=3, resume=True)
    message = str(error.value)
    assert "action: shape existing (2,), requested (3,)" in message
    assert "observation.state" in message
    assert "truth.state" not in message
    with pytest.raises(SchemaMismatchError, match="fps"):
        DemoWriter(written, fps=20, resume=True)
    assert tree_digest(written) == before


def test_resume_with_the_same_schema_appends(written, episodes, tmp_path):
    root = copy_of(written, tmp_path)
    with DemoWriter(root, resume=True) as writer:
        assert writer.num_episodes == 2
        for frame in episodes[0][:7]:
            writer.add_frame(**frame)
        writer.end_episode()
        assert writer.num_episodes == 3 and writer.episodes_written == 1
    dataset = load(root)
    assert dataset.num_episodes == 3 and dataset.num_frames == 2 * STEPS + 7
    item = dataset[2 * STEPS + 6]
    assert int(item["episode_index"]) == 2 and int(item["frame_index"]) == 6
    image = (item[IMAGE_KEY].permute(1, 2, 0).numpy() * 255).astype(np.float32)
    assert np.abs(image - episodes[0][6]["image"]).mean() < 8.0
    np.testing.assert_allclose(item["action"].numpy(), episodes[0][6]["action"], atol=1e-6)


def test_overwrite_replaces_the_dataset(written, episodes, tmp_path):
    root = copy_of(written, tmp_path)
    write(root, episodes[:1], overwrite=True)
    dataset = load(root)
    assert dataset.num_episodes == 1 and dataset.num_frames == STEPS


def test_overwrite_never_deletes_a_directory_that_is_not_a_dataset(tmp_path):
    root = tmp_path / "precious"
    root.mkdir()
    (root / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not a LeRobot dataset"):
        DemoWriter(root, overwrite=True)
    assert (root / "notes.txt").read_text() == "keep me"


def test_interrupted_collection_keeps_finished_episodes(episodes, tmp_path):
    root = tmp_path / "interrupted"
    with pytest.raises(KeyboardInterrupt):
        with DemoWriter(root) as writer:
            for frame in episodes[0]:
                writer.add_frame(**frame)
            writer.end_episode()
            for frame in episodes[1][:5]:
                writer.add_frame(**frame)
            raise KeyboardInterrupt
    assert not (root / "images").exists()
    dataset = load(root)
    assert dataset.num_episodes == 1 and dataset.num_frames == STEPS
    assert dataset[STEPS - 1][IMAGE_KEY].shape == (3, 256, 256)


def test_resume_creates_a_missing_dataset_and_an_empty_one_is_not_left_behind(episodes, tmp_path):
    root = tmp_path / "fresh"
    with pytest.raises(KeyboardInterrupt):
        with DemoWriter(root, resume=True) as writer:
            writer.add_frame(**episodes[0][0])
            raise KeyboardInterrupt
    assert not root.exists()


def test_ctrl_c_while_saving_finishes_the_episode_first(episodes, tmp_path, monkeypatch):
    root = tmp_path / "sigint"
    with pytest.raises(KeyboardInterrupt):
        with DemoWriter(root) as writer:
            for frame in episodes[0]:
                writer.add_frame(**frame)
            save = writer.dataset.save_episode

            def save_with_ctrl_c(*args, **kwargs):
                os.kill(os.getpid(), signal.SIGINT)
                save(*args, **kwargs)

            monkeypatch.setattr(writer.dataset, "save_episode", save_with_ctrl_c)
            writer.end_episode()
    assert writer.episodes_written == 1
    dataset = load(root)
    assert dataset.num_episodes == 1 and dataset.num_frames == STEPS


def test_wrong_state_length_is_rejected(episodes, tmp_path):
    with DemoWriter(tmp_path / "bad") as writer:
        with pytest.raises(ValueError, match="observation.state has 4 entries"):
            writer.add_frame(**dict(episodes[0][0], state=np.zeros(4)))


def test_lerobot_dataset_viz_writes_an_rrd_of_the_episode_s_frames(written, episodes, tmp_path):
    viz = Path(sys.executable).parent / "lerobot-dataset-viz"
    out = tmp_path / "viz"
    result = subprocess.run(
        [str(viz), "--repo-id", f"local/{written.name}", "--root", str(written), "--episode-index", "0",
         "--save", "1", "--output-dir", str(out), "--num-workers", "0"],
        capture_output=True, text=True, timeout=300, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert result.returncode == 0, result.stderr[-2000:]
    logged = rrd_rows(out / f"local_{written.name}_episode_0.rrd")
    frames = [(frame_index, np.asarray(buffer[0], np.uint8), fmt[0])
              for frame_index, (buffer, fmt) in sorted(logged["/observation.images.wrist"].items())]
    assert [f for f, _, _ in frames] == list(range(STEPS))  # one wrist image per frame of episode 0
    assert all((fmt["width"], fmt["height"]) == (256, 256) and image.size == 256 * 256 * 3 for _, image, fmt in frames)
    for (_, image, _), frame in zip(frames, episodes[0]):  # the episode's own frames, through the video codec
        assert np.abs(image.reshape(256, 256, 3).astype(int) - frame["image"]).mean() < 4
    actions = [logged["/action"][f][0] for f in range(STEPS)]  # Scalars: one value per action axis
    np.testing.assert_array_equal(np.array(actions, np.float32), [frame["action"] for frame in episodes[0]])


def rrd_rows(path: Path) -> dict[str, dict[int, tuple]]:
    """What a rerun recording logged: per entity path, frame index -> the row's other values."""
    rows: dict[str, dict[int, tuple]] = {}
    for chunk in RrdReader(path).store().stream().to_chunks():
        batch = chunk.to_record_batch().to_pydict()
        if "frame_index" not in batch:
            continue
        values = [k for k in batch if ":" in k]  # the archetype's components, e.g. Image:buffer, Image:format
        for row, frame_index in enumerate(batch["frame_index"]):
            rows.setdefault(chunk.entity_path, {})[frame_index] = tuple(batch[k][row] for k in values)
    return rows


# ---------------------------------------------------------------------------------- crash safety
def test_every_episode_has_its_own_closed_files_and_the_root_only_ever_holds_commits(written, episodes, tmp_path):
    import pyarrow.parquet as pq
    root = copy_of(written, tmp_path)
    for directory in ("data", "meta/episodes", "videos/observation.images.wrist"):
        assert len(list((root / directory).glob("chunk-000/*"))) == 2, directory
    for path in root.rglob("*.parquet"):
        pq.read_metadata(path)  # every footer is written
    with DemoWriter(root, resume=True) as writer:
        for frame in episodes[0][:4]:
            writer.add_frame(**frame)
        assert check_dataset(root).ok and load(root).num_episodes == 2  # frames in flight live in the staging copy
        assert not (root / "images").exists() and (writer.staging / "images").is_dir()
        writer.end_episode(seed=7)
        assert check_dataset(root).ok and load(root).num_episodes == 3
    assert not writer.staging.exists()
    assert json.loads((root / "collect_runs.json").read_text())[-1]["seeds"] == [7]


def test_overwrite_keeps_the_old_dataset_until_the_first_episode_is_committed(written, episodes, tmp_path):
    root = copy_of(written, tmp_path)
    before = tree_digest(root)
    with pytest.raises(KeyboardInterrupt):
        with DemoWriter(root, overwrite=True) as writer:
            writer.add_frame(**episodes[0][0])
            raise KeyboardInterrupt
    assert tree_digest(root) == before


def test_a_regular_file_as_root_is_refused(tmp_path):
    root = tmp_path / "file"
    root.write_text("x")
    for flags in ({}, {"resume": True}, {"overwrite": True}):
        with pytest.raises(NotADirectoryError, match="is a file, not a dataset directory"):
            DemoWriter(root, **flags)
    assert root.read_text() == "x" and [p.name for p in tmp_path.iterdir()] == ["file"]


def test_resume_refuses_other_settings_and_changes_nothing(written, tmp_path):
    root = copy_of(written, tmp_path)
    (root / "collect_runs.json").write_text(json.dumps([{"settings": {"matcher": "a", "noise": 0.0}, "seeds": [0, 1],
                                                         "first_episode": 0}]))
    before = tree_digest(root)
    with pytest.raises(SettingsMismatchError, match="noise: dataset 0.0, requested 0.3"):
        DemoWriter(root, resume=True, settings={"matcher": "a", "noise": 0.3})
    assert tree_digest(root) == before
    DemoWriter(root, resume=True, settings={"matcher": "a", "noise": 0.0}).close()


def old_writer_damage(root: Path) -> None:
    """What the old writer left when killed while appending: info.json claiming two more episodes and
    a data file without its parquet footer."""
    info = json.loads((root / "meta/info.json").read_text())
    info.update(total_episodes=info["total_episodes"] + 2, total_frames=info["total_frames"] + 2 * STEPS)
    (root / "meta/info.json").write_text(json.dumps(info))
    data = root / "data/chunk-000/file-001.parquet"
    data.write_bytes(data.read_bytes()[:-200])


def test_resume_repairs_a_damaged_dataset_to_its_last_complete_episode(written, episodes, tmp_path):
    root = copy_of(written, tmp_path)
    (root / "collect_runs.json").write_text(json.dumps([{"settings": {}, "first_episode": 0, "seeds": [5, 6]}]))
    old_writer_damage(root)
    check = check_dataset(root)
    assert not check.ok and check.complete_episodes == 1 and check.claimed_episodes == 4
    assert any("data/chunk-000/file-001.parquet: unreadable" in p for p in check.problems)
    with pytest.raises(Exception):
        load(root)
    with DemoWriter(root, resume=True) as writer:
        assert "kept episodes 0-0" in writer.repair_report and "dropped episodes 1-3" in writer.repair_report
        assert writer.num_episodes == 1
        for frame in episodes[1]:
            writer.add_frame(**frame)
        writer.end_episode(seed=6)
    assert check_dataset(root).ok
    dataset = load(root)
    assert dataset.num_episodes == 2 and dataset.num_frames == 2 * STEPS
    np.testing.assert_allclose(dataset[STEPS + 3]["action"].numpy(), episodes[1][3]["action"], atol=1e-6)
    runs = json.loads((root / "collect_runs.json").read_text())
    assert [r.get("seeds") for r in runs] == [[5], None, [6]] and runs[1]["dropped_episodes"] == [1, 2, 3]
    backups = list(tmp_path.glob(".demos.before-repair-*"))
    assert len(backups) == 1 and (backups[0] / "data/chunk-000/file-001.parquet").exists()


def test_resume_refuses_a_dataset_it_cannot_repair(written, tmp_path):
    root = copy_of(written, tmp_path)
    (root / "meta/info.json").write_text('{"codebase_version": "v3.0", "fps": 1')  # truncated mid-write
    before = tree_digest(root)
    with pytest.raises(DatasetDamagedError, match="meta/info.json is missing or unreadable.*--overwrite"):
        DemoWriter(root, resume=True)
    assert tree_digest(root) == before


def test_repair_filters_a_legacy_file_that_mixes_kept_and_lost_episodes(episodes, tmp_path):
    """A dataset in lerobot's own layout (all episodes in one data file) whose last episode's metadata
    row was lost (buffered when the writer died): the data file is filtered to the complete episodes."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq
    root = tmp_path / "legacy"
    dataset = LeRobotDataset.create("local/legacy", fps=10, features=servo_features(2), root=root, use_videos=True)
    for frames in (*episodes, episodes[0]):
        for frame in frames:
            dataset.add_frame({IMAGE_KEY: frame["image"], "observation.state": frame["state"].astype(np.float32),
                               GOAL_IMAGE_KEY: frame["goal_image"], "truth.state": frame["truth"],
                               "action": frame["action"], "next.reward": np.array([frame["reward"]], np.float32),
                               "next.done": np.array([frame["done"]]), "next.truncated": np.array([frame["truncated"]]),
                               "next.success": np.array([frame["success"]]), "task": DEFAULT_TASK})
        dataset.save_episode()
    dataset.finalize()
    assert len(list(root.glob("data/*/*.parquet"))) == 1
    meta = next(root.glob("meta/episodes/*/*.parquet"))
    table = pq.read_table(meta)
    pq.write_table(table.filter(pc.less(table["episode_index"], 2)), meta)
    check = check_dataset(root)
    assert check.complete_episodes == 2 and any("frames of incomplete episodes 2" in p for p in check.problems)
    with DemoWriter(root, resume=True) as writer:
        assert writer.num_episodes == 2 and "dropped episodes 2" in writer.repair_report
    assert check_dataset(root).ok
    repaired = load(root)
    assert repaired.num_episodes == 2 and repaired.num_frames == 2 * STEPS
    np.testing.assert_allclose(repaired[2 * STEPS - 1]["action"].numpy(), episodes[1][-1]["action"], atol=1e-6)


# ---------------------------------------------------------------- one writer per root; checked reads
REPO = Path(__file__).resolve().parents[1]


def file_digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_second_writer_on_a_held_root_is_refused_naming_the_first(written, episodes, tmp_path):
    root = copy_of(written, tmp_path)
    with DemoWriter(root, resume=True) as first:
        for flags in (dict(resume=True), dict(overwrite=True)):
            with pytest.raises(DatasetLockedError, match=rf"pid {os.getpid()}, started .*nothing was changed"):
                DemoWriter(root, **flags)
        for frame in episodes[0]:
            first.add_frame(**frame)
        first.end_episode()  # the first writer is unaffected by the refusals
    with DemoWriter(root, resume=True) as second:  # close() released the root
        assert second.num_episodes == 3
    assert check_dataset(root).ok and load(root).num_episodes == 3


def test_a_second_collector_on_a_held_root_exits_at_once_and_the_first_s_dataset_is_unchanged(written, tmp_path):
    root = copy_of(written, tmp_path)
    before = file_digests(root)
    with DemoWriter(root, resume=True):
        process = subprocess.run([sys.executable, str(REPO / "scripts" / "collect_demos.py"), "--root", str(root),
                                  "--resume", "--episodes", "2"], cwd=REPO, capture_output=True, text=True,
                                 timeout=300)
        assert file_digests(root) == before
    assert process.returncode == 1, process.stderr[-2000:]
    lines = process.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in process.stderr, process.stderr[-2000:]
    assert f"{root} is being written by another process (pid {os.getpid()}, started " in lines[0]
    assert file_digests(root) == before and check_dataset(root).ok and load(root).num_episodes == 2


def truncate_a_data_file(root: Path) -> None:
    data = root / "data/chunk-000/file-001.parquet"
    data.write_bytes(data.read_bytes()[:-200])


def test_training_on_damaged_demos_exits_with_one_line_naming_the_repair(written, tmp_path):
    sys.path.insert(0, str(REPO / "scripts"))
    import train_sac

    from pipeline.data.collect import CollectConfig

    root = copy_of(written, tmp_path)
    (root / "collect_runs.json").write_text(json.dumps([dict(settings=CollectConfig().data_settings())]))
    truncate_a_data_file(root)
    before, out = file_digests(root), tmp_path / "run"
    with pytest.raises(SystemExit) as refused:
        train_sac.main(["--bc-warmstart", "--demos", str(root), "--out", str(out)])
    message = str(refused.value.code)
    assert message.startswith(f"train_sac: {root} is damaged (episode 1: its data file data/chunk-000/file-001")
    assert "\n" not in message and message.endswith(f"python scripts/repair_dataset.py {root}")
    assert file_digests(root) == before and not out.exists()


def test_the_named_repair_command_repairs_the_dataset(written, tmp_path):
    sys.path.insert(0, str(REPO / "scripts"))
    import repair_dataset

    root = copy_of(written, tmp_path)
    truncate_a_data_file(root)
    before = file_digests(root)
    assert repair_dataset.main([str(root), "--check"]) == 1 and file_digests(root) == before
    assert repair_dataset.main([str(root)]) == 0
    assert check_dataset(root).ok and load(root).num_episodes == 1
    assert repair_dataset.main([str(root)]) == 0  # consistent: nothing to do
