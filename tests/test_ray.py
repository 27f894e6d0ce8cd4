"""Collection and evaluation on a local Ray instance give what a local run gives; a worker that
dies keeps the finished episodes valid and ``--resume`` fills in the rest. Skipped without the
``ray`` extra (``make test-ray`` installs it from ``requirements/lock-ray.txt``)."""

import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import collect_demos  # noqa: E402

from pipeline.data.validate import parquet_bytes  # noqa: E402
from pipeline.distributed import connect, with_ray_default  # noqa: E402
from pipeline.evaluation import controller_factory, evaluate, evaluate_on_ray  # noqa: E402
from pipeline.servo_env import make_servo_env  # noqa: E402

COLUMNS = ("observation.state", "truth.state", "action", "next.reward", "episode_index",
           "frame_index")


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    connect("local", num_cpus=2)
    yield
    ray.shutdown()


def table(root: Path) -> dict[str, np.ndarray]:
    data = LeRobotDataset(f"local/{root.name}", root=root).hf_dataset.with_format("numpy")
    return {c: np.stack(data[c]) for c in COLUMNS}


def assert_same_frames(a: Path, b: Path):
    ta, tb = table(a), table(b)
    for column in COLUMNS:
        np.testing.assert_array_equal(ta[column], tb[column], err_msg=column)


def test_ray_flag_parsing():
    assert with_ray_default(["--ray"]) == ["--ray", "local"]
    assert with_ray_default(["--ray", "--episodes", "2"]) == ["--ray", "local", "--episodes", "2"]
    assert with_ray_default(["--ray", "auto"]) == ["--ray", "auto"]


def test_collection_through_ray_is_frame_for_frame_a_local_run(tmp_path):
    local, remote = tmp_path / "local", tmp_path / "remote"
    collect_demos.main(["--episodes", "3", "--root", str(local), "--seed", "7", "--noise", "0.3"])
    summary = collect_demos.main(["--episodes", "3", "--root", str(remote), "--seed", "7", "--noise", "0.3",
                                  "--ray", "--num-envs", "2"])
    assert summary["episodes"] == 3
    assert_same_frames(local, remote)
    assert parquet_bytes(local) == parquet_bytes(remote)


def test_a_dead_worker_keeps_finished_episodes_and_resume_completes(tmp_path):
    clean, broken = tmp_path / "clean", tmp_path / "broken"
    cheap = ["--matcher", "pixel_ncc", "--num-distractors", "0", "--seed", "20"]  # short episodes, same settings
    collect_demos.main(["--episodes", "6", "--root", str(clean), *cheap])

    def kill_a_worker_after_the_first_episode():
        deadline = time.time() + 600
        while time.time() < deadline:
            try:
                if json.loads((broken / "meta" / "info.json").read_text())["total_episodes"] >= 1:
                    break
            except (OSError, ValueError, KeyError):  # not written yet, or being written
                pass
            time.sleep(0.5)
        ray.kill(ray.get_actor("servo-worker-1"))

    killer = threading.Thread(target=kill_a_worker_after_the_first_episode, daemon=True)
    killer.start()
    # 6 seeds on 2 workers, two queued each: when the first episode is committed, worker 1 still has work
    summary = collect_demos.main(["--episodes", "6", "--root", str(broken), *cheap, "--ray", "--num-envs", "2"])
    killer.join(timeout=60)
    assert summary["error"].startswith("WorkerDied") and collect_demos.exit_status(summary) == 1
    kept = LeRobotDataset("local/broken", root=broken)
    assert 1 <= kept.meta.total_episodes < 6 and len(kept) == kept.meta.total_frames
    collect_demos.main(["--episodes", str(6 - kept.meta.total_episodes), "--root", str(broken), *cheap, "--resume"])
    assert_same_frames(clean, broken)


def test_evaluation_through_ray_matches_local():
    env = make_servo_env()
    try:
        local, _ = evaluate(env, controller_factory("ibvs")(env), 3, seed_offset=1_000_000)
    finally:
        env.close()
    remote, episodes = evaluate_on_ray(make_servo_env, controller_factory("ibvs"), 3, num_workers=2,
                                       seed_offset=1_000_000, record_first=True)
    assert remote == local
    assert len(episodes[0].images) == episodes[0].length + 1 and not episodes[1].images


def test_sweep_trains_each_seed_as_a_ray_task_and_gathers_a_table(tmp_path):
    import sweep

    demos = tmp_path / "demos"
    collect_demos.main(["--episodes", "2", "--root", str(demos), "--matcher", "pixel_ncc", "--num-distractors", "0",
                        "--noise", "0.3"])
    results = sweep.main(["--seeds", "0", "1", "--online-episodes", "1", "--eval-every", "1", "--eval-episodes", "1",
                          "--final-eval-episodes", "1", "--max-episode-steps", "10", "--bc-warmstart", "--demos",
                          str(demos), "--sac.bc-steps", "50", "--sac.critic-pretrain-steps", "20",
                          "--sac.batch-size", "32", "--ray", "--out", str(tmp_path / "sweep")])
    assert sorted(results) == ["default_seed0", "default_seed1"]
    for name in results:  # every run's files came back to the driver
        run = tmp_path / "sweep" / name
        assert json.loads((run / "final_eval.json").read_text())["online_episodes"] == 1
        assert (run / "agent_bc.pt").stat().st_size > 0 and (run / "train_episodes.csv").exists()
    table = (tmp_path / "sweep" / "results.md").read_text()
    assert "| default_seed1 |" in table and "| default | 2 |" in table
