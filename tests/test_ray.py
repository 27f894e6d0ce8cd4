"""Collection and evaluation on a local Ray instance give what a local run gives; a worker that
dies keeps the finished episodes valid and ``--resume`` fills in the rest; a head and a worker node
started as docs/design.md's cluster recipe says, with a token, collect what a local run collects and
refuse a driver with another token. Skipped without the ``ray`` extra (``make test-ray`` installs it
from ``requirements/lock-ray.txt``; CI runs it after ``make test``)."""

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import collect_demos  # noqa: E402
import sweep  # noqa: E402

from pipeline.data.validate import parquet_bytes  # noqa: E402
from pipeline.data import collect as collection  # noqa: E402
from pipeline.distributed import connect, ray_episodes  # noqa: E402
from pipeline.evaluation import controller_factory, evaluate, evaluate_on_ray  # noqa: E402
from pipeline.rl.sac import SACAgent  # noqa: E402
from pipeline.servo_env import make_servo_env  # noqa: E402

COLUMNS = ("observation.state", "truth.state", "action", "next.reward", "episode_index",
           "frame_index")


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    connect("local", num_cpus=2)
    yield
    ray.shutdown()


CHEAP = ["--matcher", "pixel_ncc", "--num-distractors", "0", "--seed", "20"]
"""Short episodes, same settings in every run that is compared."""


def table(root: Path, episodes: int | None = None) -> dict[str, np.ndarray]:
    """The compared columns of a dataset, of its first ``episodes`` episodes (None: all)."""
    data = LeRobotDataset(f"local/{root.name}", root=root).hf_dataset.with_format("numpy")
    columns = {c: np.stack(data[c]) for c in COLUMNS}
    if episodes is None:
        return columns
    keep = columns["episode_index"] < episodes
    return {c: v[keep] for c, v in columns.items()}


def assert_same_frames(a: Path, b: Path, episodes: int | None = None):
    ta, tb = table(a, episodes), table(b, episodes)
    for column in COLUMNS:
        np.testing.assert_array_equal(ta[column], tb[column], err_msg=column)


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    """Six cheap episodes collected locally (seeds 20-25): what the Ray runs are compared with."""
    root = tmp_path_factory.mktemp("ray") / "clean"
    collect_demos.main(["--episodes", "6", "--root", str(root), *CHEAP])
    return root


def test_collection_through_ray_is_frame_for_frame_a_local_run(tmp_path):
    local, remote = tmp_path / "local", tmp_path / "remote"
    collect_demos.main(["--episodes", "3", "--root", str(local), "--seed", "7", "--noise", "0.3"])
    summary = collect_demos.main(["--episodes", "3", "--root", str(remote), "--seed", "7", "--noise", "0.3",
                                  "--ray", "--num-envs", "2"])
    assert summary["episodes"] == 3
    assert_same_frames(local, remote)
    assert parquet_bytes(local) == parquet_bytes(remote)


def test_a_dead_worker_keeps_finished_episodes_and_resume_completes(tmp_path, clean, monkeypatch):
    broken = tmp_path / "broken"

    def killing_worker_1_after_the_first_commit(*args, **kwargs):
        episodes = ray_episodes(*args, **kwargs)
        yield next(episodes)  # the driver commits it, then asks for the next one
        ray.kill(ray.get_actor("servo-worker-1"))
        yield from episodes

    monkeypatch.setattr(collection, "ray_episodes", killing_worker_1_after_the_first_commit)
    # 6 seeds on 2 workers, two queued each: after the first commit, worker 1 is still given seeds
    summary = collect_demos.main(["--episodes", "6", "--root", str(broken), *CHEAP, "--ray", "--num-envs", "2"])
    assert summary["error"].startswith("WorkerDied") and collect_demos.exit_status(summary) == 1
    kept = LeRobotDataset("local/broken", root=broken)
    assert 1 <= kept.meta.total_episodes < 6 and len(kept) == kept.meta.total_frames
    collect_demos.main(["--episodes", str(6 - kept.meta.total_episodes), "--root", str(broken), *CHEAP, "--resume"])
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
        assert SACAgent.load(run / "agent_bc.pt").counters["bc_steps"] == 50  # the warm start's clone
        assert len((run / "train_episodes.csv").read_text().splitlines()) == 2  # header, the online episode
    table = (tmp_path / "sweep" / "results.md").read_text()
    assert "| default_seed1 |" in table and "| default | 2 |" in table


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("", 0))
        return probe.getsockname()[1]


def start_node(args: list[str], env: dict) -> tuple[subprocess.Popen, list[str]]:
    """``ray start ARGS --block`` in a process group of its own (every Ray process it starts stays in
    it), returned once it says the runtime started, with its output (drained by a thread)."""
    node = subprocess.Popen([str(Path(sys.executable).parent / "ray"), "start", *args, "--disable-usage-stats",
                             "--block"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    output = []
    for line in node.stdout:
        output.append(line)
        if "Ray runtime started" in line:
            threading.Thread(target=lambda: output.extend(node.stdout), daemon=True).start()
            return node, output
    node.wait()
    raise AssertionError(f"ray start {' '.join(args)} exited {node.returncode}:\n" + "".join(output)[-3000:])


def test_a_head_and_a_worker_with_a_token_collect_what_a_local_run_collects(tmp_path, clean):
    """docs/design.md's recipe on one machine: a token file (mode 600) named by RAY_AUTH_TOKEN_PATH on
    the head, the worker and the driver; the head has no CPUs, so both episode actors run on the worker
    node. A driver holding another token (RAY_AUTH_TOKEN, which comes before the file) is refused with Ray's
    AuthenticationError."""
    token = tmp_path / "auth_token"
    token.write_text(secrets.token_hex(32) + "\n")  # as the recipe's print() writes it
    token.chmod(0o600)
    env = {k: v for k, v in os.environ.items() if k != "RAY_AUTH_TOKEN"} | {"RAY_AUTH_TOKEN_PATH": str(token)}
    ip, port = ray.util.get_node_ip_address(), free_port()
    address = f"{ip}:{port}"
    # the head's session files (and the address a bare ray.init() would join) in a folder of their own,
    # with a path short enough for its Unix sockets
    temp_dir = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))
    nodes = []
    try:
        nodes.append(start_node(["--head", "--node-ip-address", ip, "--port", str(port), "--num-cpus", "0",
                                 "--temp-dir", str(temp_dir)], env))
        nodes.append(start_node(["--address", address, "--node-ip-address", ip, "--num-cpus", "2"], env))
        collect = [sys.executable, str(REPO / "scripts" / "collect_demos.py"), "--episodes", "2", *CHEAP,
                   "--ray", address, "--num-envs", "2"]
        root = tmp_path / "cluster"
        done = subprocess.run([*collect, "--root", str(root)], env=env, cwd=REPO, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr[-3000:]
        summary = json.loads(done.stdout.strip().splitlines()[-1])
        assert summary["episodes"] == 2 and summary["error"] is None
        assert_same_frames(clean, root, episodes=2)
        assert LeRobotDataset("local/cluster", root=root).meta.total_episodes == 2

        stranger = subprocess.run([*collect, "--root", str(tmp_path / "refused")], cwd=REPO, capture_output=True,
                                  text=True, env=env | {"RAY_AUTH_TOKEN": secrets.token_hex(32)})
        assert stranger.returncode != 0 and "AuthenticationError" in stranger.stderr, stranger.stderr[-3000:]
        assert not (tmp_path / "refused" / "data").exists()
    finally:
        for node, _ in reversed(nodes):
            os.killpg(node.pid, signal.SIGKILL)
            node.wait()
        shutil.rmtree(temp_dir, ignore_errors=True)
