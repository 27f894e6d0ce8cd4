"""A lerobot policy trained by lerobot-train on recorded demos, run in our env through both entry points
(lerobot's own evaluation, ``evaluate.py --checkpoint NAME=pretrained_model``): the same episode on the
same seed. Needs the ``train`` extra (``make test-train``); real sim, real lerobot-train."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("accelerate", reason="lerobot-train needs the train extra: make test-train")

from pipeline.evaluation import EVAL_SEED_OFFSET  # noqa: E402
from pipeline.lerobot_env.evaluation import lerobot_eval  # noqa: E402
from pipeline.lerobot_policy import is_lerobot_checkpoint  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import collect_demos  # noqa: E402
import evaluate  # noqa: E402

BIN = Path(sys.executable).parent
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def policy(tmp_path_factory) -> Path:
    """ACT after 2 lerobot-train steps on one recorded episode (a small transformer: only the plumbing is tested)."""
    space = tmp_path_factory.mktemp("act")
    collect_demos.main(["--episodes", "1", "--root", str(space / "demos"), "--seed", "3", "--noise", "0"])
    subprocess.run([str(BIN / "lerobot-train"), "--dataset.repo_id=local/demos", f"--dataset.root={space / 'demos'}",
                    "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false",
                    "--policy.pretrained_backbone_weights=null", "--policy.chunk_size=5", "--policy.n_action_steps=1",
                    "--policy.dim_model=64", "--policy.dim_feedforward=128", "--policy.n_encoder_layers=1",
                    "--steps=2", "--batch_size=2", "--num_workers=0", "--save_freq=2", "--wandb.enable=false",
                    f"--output_dir={space / 'train'}"], check=True, capture_output=True)
    path = space / "train" / "checkpoints" / "last" / "pretrained_model"
    assert is_lerobot_checkpoint(path)
    return path


def test_both_entry_points_run_the_same_episode(policy, tmp_path):
    ours = evaluate.main(["--checkpoint", f"act={policy}", "--controllers", "checkpoint", "--episodes", "1",
                          "--explain-failures", "0", "--out", str(tmp_path / "eval")])["act"]
    theirs = lerobot_eval(policy, 1, EVAL_SEED_OFFSET)
    assert theirs["success_rate"] == ours["success_rate"] == theirs["pc_success"] / 100
    assert abs(theirs["median_final_px_error"] - ours["median_final_px_error"]) < 1e-2


def test_lerobot_eval_builds_our_env_offline(policy, tmp_path):
    out = tmp_path / "lerobot_eval"
    subprocess.run([str(BIN / "lerobot-eval"), "--env.discover_packages_path=pipeline.lerobot_env",
                    "--env.type=ur5e_servo", f"--policy.path={policy}", "--policy.device=cpu", "--eval.n_episodes=1",
                    "--eval.batch_size=1", f"--seed={EVAL_SEED_OFFSET}", f"--output_dir={out}"], check=True,
                   capture_output=True)
    info = json.loads((out / "eval_info.json").read_text())
    ours = lerobot_eval(policy, 1, EVAL_SEED_OFFSET)
    assert info["overall"]["pc_success"] == ours["pc_success"]
