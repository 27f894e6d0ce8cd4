"""scripts/collect_demos.py end to end: real sim, real matcher, real mink expert, real LeRobot files."""

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from pipeline.data.collect import CollectConfig, make_demo_env

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import collect_demos


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos") / "servo"
    # clean demos (the recipe's DART noise is 0.3): the expert's own precision, and labels = executed actions
    summary = collect_demos.main(["--episodes", "2", "--root", str(root), "--seed", "3", "--noise", "0"])
    return root, summary


def tree_digest(root: Path) -> dict:
    """sha256 of every file under ``root``: a refused command changed nothing, not even a byte."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_summary_and_dataset_agree(dataset):
    root, summary = dataset
    ds = LeRobotDataset("local/servo", root=root)
    assert summary["episodes"] == ds.meta.total_episodes == 2
    assert summary["frames"] == ds.meta.total_frames == len(ds)
    assert summary["success_rate"] == 1.0 and summary["median_final_px_error"] < 1.0
    for key in ("observation.images.wrist", "observation.images.goal", "observation.state", "truth.state", "action",
                "next.reward", "next.done", "next.success"):
        assert key in ds.meta.features
    item = ds[0]
    assert item["observation.images.wrist"].shape == (3, 256, 256)
    assert item["observation.state"].shape == (5,)
    assert summary["requested"] == 2 and summary["interrupted"] is False and summary["error"] is None
    run = json.loads((root / "collect_runs.json").read_text())[0]
    assert run["seeds"] == [3, 4] and run["first_episode"] == 0
    assert run["settings"] == CollectConfig(noise=0.0).data_settings()
    assert run["settings"]["matcher"] == CollectConfig().data_settings()["matcher"]  # the recipe's, as a record


def test_replaying_recorded_actions_reproduces_recorded_states(dataset):
    root, _ = dataset
    ds = LeRobotDataset("local/servo", root=root)
    columns = ds.hf_dataset.with_format("numpy")
    episode = np.asarray(columns["episode_index"])
    states = np.stack(columns["observation.state"])[episode == 0]
    actions = np.stack(columns["action"])[episode == 0]
    env = make_demo_env(CollectConfig(noise=0.0))
    try:
        obs, _ = env.reset(seed=3)
        replayed = [obs["state"][0].numpy()]
        for action in actions[:-1]:
            obs, *_ = env.step(torch.as_tensor(action[None]))
            replayed.append(obs["state"][0].numpy())
    finally:
        env.close()
    np.testing.assert_allclose(np.stack(replayed), states, atol=1e-4)


def test_existing_dataset_is_refused_without_a_flag(dataset):
    root, _ = dataset
    before = tree_digest(root)
    with pytest.raises(SystemExit, match="--resume"):
        collect_demos.main(["--episodes", "1", "--root", str(root)])
    with pytest.raises(SystemExit, match="observation.state|action"):
        collect_demos.main(["--episodes", "1", "--root", str(root), "--resume", "--control-mode", "pd_tool_vel_z"])
    assert tree_digest(root) == before


def test_resume_appends_with_the_next_seeds(tmp_path):
    root = tmp_path / "resumed"
    collect_demos.main(["--episodes", "1", "--root", str(root), "--seed", "10"])
    summary = collect_demos.main(["--episodes", "1", "--root", str(root), "--seed", "10", "--resume"])
    assert summary["dataset_episodes"] == 2
    runs = json.loads((root / "collect_runs.json").read_text())
    assert [r["seeds"] for r in runs] == [[10], [11]]
    assert LeRobotDataset("local/resumed", root=root).meta.total_episodes == 2
    before = tree_digest(root)
    for flags, setting in ((["--matcher", "pixel_ncc"], "matcher"), (["--num-distractors", "0"], "num_distractors"),
                           (["--noise", "0"], "noise")):  # the recipe's noise is 0.3
        with pytest.raises(SystemExit, match=f"other settings: {setting}: dataset"):
            collect_demos.main(["--episodes", "1", "--root", str(root), "--resume", *flags])
    with pytest.raises(SystemExit, match="already holds episodes of seeds 10..11"):
        collect_demos.main(["--episodes", "2", "--root", str(root), "--seed", "8", "--resume"])
    assert tree_digest(root) == before


def test_a_regular_file_as_root_is_refused_before_anything_is_written(tmp_path):
    root = tmp_path / "file"
    root.write_text("not a dataset")
    for flags in ([], ["--resume"], ["--overwrite"]):
        with pytest.raises(SystemExit, match="is a file, not a dataset directory"):
            collect_demos.main(["--episodes", "1", "--root", str(root), *flags])
    assert root.read_text() == "not a dataset" and sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_sigint_keeps_finished_episodes(tmp_path):
    """Ctrl-C once the progress bar shows an episode written (its output read as it comes, no clock): the
    run exits 130 with every finished episode committed."""
    root = tmp_path / "interrupted"
    process = subprocess.Popen(
        [sys.executable, str(REPO / "scripts" / "collect_demos.py"), "--episodes", "200", "--root", str(root)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        # a shell's background job inherits SIGINT ignored; the child must see Ctrl-C
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    output = b""
    while not re.search(rb"\b[1-9]\d*/200 \[", output):  # tqdm: at least one episode written
        chunk = os.read(process.stdout.fileno(), 65536)
        if not chunk:  # the collector exited first
            process.wait()
            pytest.fail(f"exit {process.returncode} before an episode was written:\n" + output.decode()[-2000:])
        output += chunk
    process.send_signal(signal.SIGINT)
    text = (output + process.communicate()[0]).decode()
    assert process.returncode == 130, text[-2000:]  # the run did not write what was asked
    summary = json.loads(text.strip().splitlines()[-1])
    assert summary["interrupted"] is True
    ds = LeRobotDataset("local/interrupted", root=root)
    assert 1 <= ds.meta.total_episodes == summary["dataset_episodes"] == summary["episodes"] < 200
    assert json.loads((root / "collect_runs.json").read_text())[0]["seeds"] == list(range(summary["episodes"]))
    assert len(ds) == ds.meta.total_frames


def test_the_variant_s_recipe_is_the_command_line_s_defaults():
    """``--variant X`` makes X's recipe the defaults (episodes, root, every data setting); a flag changes its
    own field only."""
    from pipeline.recipes import RECIPES, demos_root

    args = collect_demos.parse_args([])
    assert (args.episodes, args.root, args.data) == (50, Path("datasets/default_demos"), CollectConfig())
    for variant, recipe in RECIPES.items():
        args = collect_demos.parse_args(["--variant", variant])
        assert args.data == CollectConfig.for_variant(variant) and args.data.variant == variant
        assert (args.episodes, args.root) == (recipe.demo_episodes, Path(demos_root(variant)))
    args = collect_demos.parse_args(["--variant=realistic", "--noise", "0", "--relocalise", "4"])
    assert args.data == CollectConfig.for_variant("realistic", noise=0.0, relocalise=4)
    assert args.data.matcher == "robust"  # the recipe's, left unset
