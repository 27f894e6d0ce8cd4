"""Schema-2 demos as lerobot's trainer reads them (no privileged input, the goal image in), old
datasets refused with the command that records them again, and the servo task as lerobot's
evaluation builds it (``pipeline.lerobot_env``): real sim, real matcher, real lerobot."""

import json
import shutil
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.envs.factory import make_env
from lerobot.envs.utils import env_to_policy_features, preprocess_observation
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.factory import make_policy
from lerobot.utils.feature_utils import dataset_to_policy_features

import tasks
from pipeline.data import GOAL_IMAGE_KEY, IMAGE_KEY, TRUTH_KEY, TRUTH_NAMES, servo_features
from pipeline.data.schema import LEGACY_TRUTH_KEY
from pipeline.evaluation import EVAL_SEED_OFFSET
from pipeline.lerobot_env import GYM_ID, UR5eServoEnvConfig
from pipeline.rl.demos import DemoSettingsError, demo_buffer
from pipeline.rollout import proportional_policy, run_episode
from pipeline.servo_env import make_servo_env
from tasks.visual_servo import wrist_rgb

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import collect_demos  # noqa: E402
import evaluate  # noqa: E402
import train_sac  # noqa: E402

SEED = 3


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("lerobot") / "demos"
    collect_demos.main(["--episodes", "1", "--root", str(root), "--seed", str(SEED), "--noise", "0"])
    return root


@pytest.fixture(scope="module")
def legacy(tmp_path_factory) -> Path:
    """A dataset of schema 1 (the truth in observation.environment_state, no goal image), by lerobot itself."""
    root = tmp_path_factory.mktemp("legacy") / "old_demos"
    features = servo_features()
    del features[GOAL_IMAGE_KEY]
    features[LEGACY_TRUTH_KEY] = features.pop(TRUTH_KEY)
    dataset = LeRobotDataset.create("local/old_demos", fps=10, features=features, root=root, use_videos=True)
    rng = np.random.default_rng(0)
    for t in range(3):
        dataset.add_frame({IMAGE_KEY: rng.integers(0, 255, (256, 256, 3), dtype=np.uint8),
                           "observation.state": np.zeros(5, np.float32), LEGACY_TRUTH_KEY: np.zeros(11, np.float32),
                           "action": np.zeros(2, np.float32), "next.reward": np.array([-1.0], np.float32),
                           "next.done": np.array([t == 2]), "next.truncated": np.array([t == 2]),
                           "next.success": np.array([False]), "task": "servo"})
    dataset.save_episode()
    dataset.finalize()
    return root


def test_act_on_our_demos_sees_both_images_and_the_matcher_state_but_no_truth(demos):
    meta = LeRobotDataset("local/demos", root=demos).meta
    assert meta.features[TRUTH_KEY]["names"] == list(TRUTH_NAMES)  # still in every row, for analysis
    config = ACTConfig(device="cpu", pretrained_backbone_weights=None)  # lerobot-train --policy.type=act
    make_policy(config, ds_meta=meta)
    assert set(config.input_features) == {IMAGE_KEY, GOAL_IMAGE_KEY, "observation.state"}
    assert config.env_state_feature is None and TRUTH_KEY not in dataset_to_policy_features(meta.features)


def test_the_goal_image_is_the_episodes_goal_in_every_frame(demos):
    dataset = LeRobotDataset("local/demos", root=demos)
    env = gym.make(tasks.ENV_ID)
    obs, _ = env.reset(seed=SEED)
    goal = obs["extra"]["goal_image"][0].numpy().astype(np.float32)
    wrist = wrist_rgb(obs)[0].numpy().astype(np.float32)
    env.close()
    first, last = (dataset[i][GOAL_IMAGE_KEY].permute(1, 2, 0).numpy() * 255 for i in (0, len(dataset) - 1))
    assert np.abs(first - last).mean() < 1.0  # constant (up to the video codec)
    assert np.abs(first - goal).mean() < 6.0 < np.abs(first - wrist).mean()  # the goal, not the first view


def test_schema_1_is_refused_with_the_command_that_records_it_again(legacy, tmp_path):
    command = f"python scripts/collect_demos.py --variant default --root {legacy} --overwrite"
    with pytest.raises(DemoSettingsError, match=command):
        demo_buffer(legacy)
    for main, argv in ((collect_demos.main, ["--root", str(legacy), "--resume", "--episodes", "1"]),
                       (train_sac.main, ["--bc-warmstart", "--demos", str(legacy), "--out", str(tmp_path / "run")])):
        with pytest.raises(SystemExit) as refused:
            main(argv)
        message = str(refused.value.code)
        assert command in message and "\n" not in message
    assert not (tmp_path / "run").exists()


def test_the_lerobot_env_gives_lerobots_layout_and_our_episode(demos):
    """The gym env lerobot's evaluation makes, driven by the IBVS law on its agent_pos, ends the seed as
    our episode loop does; its features are the dataset's, so a policy trained on one runs on the other."""
    config = UR5eServoEnvConfig()
    vec = make_env(config, n_envs=1)[config.type][0]
    law = proportional_policy(10.0, error_key="matcher")
    try:
        obs, _ = vec.reset(seed=[EVAL_SEED_OFFSET])
        batch = preprocess_observation(obs)
        assert set(batch) == {IMAGE_KEY, GOAL_IMAGE_KEY, "observation.state"}
        assert batch[IMAGE_KEY].shape == (1, 3, 256, 256) and batch[IMAGE_KEY].dtype == torch.float32
        done = False
        while not done:
            obs, _, terminated, truncated, info = vec.step(law({"state": batch["observation.state"]}).numpy())
            batch, done = preprocess_observation(obs), bool(terminated[0] or truncated[0])
        logged = vec.envs[0].unwrapped.episodes[0]
    finally:
        vec.close()
    ours = run_episode(make_servo_env(), law, EVAL_SEED_OFFSET)
    assert logged["seed"] == EVAL_SEED_OFFSET and logged["length"] == ours.length
    assert logged["success"] == ours.success and abs(logged["final_px_error"] - ours.final_px_error) < 1e-3
    features = dataset_to_policy_features(LeRobotDataset("local/demos", root=demos).meta.features)
    assert ({k: (f.type, tuple(f.shape)) for k, f in env_to_policy_features(config).items()}
            == {k: (f.type, tuple(f.shape)) for k, f in features.items()})


def test_the_env_resizes_what_it_observes():
    env = gym.make(GYM_ID, image_size=64)
    try:
        obs, info = env.reset(seed=EVAL_SEED_OFFSET)
        assert set(obs) == {"pixels", "agent_pos"} and info["is_success"] is False
        assert obs["pixels"]["wrist"].shape == obs["pixels"]["goal"].shape == (64, 64, 3)
        assert obs["pixels"]["wrist"].dtype == np.uint8 and env.observation_space.contains(obs)
        assert env.render().shape == (256, 256, 3)
    finally:
        env.close()


def test_evaluate_refuses_a_folder_that_is_no_lerobot_policy(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({}))  # no model.safetensors
    with pytest.raises(SystemExit) as refused:
        evaluate.main(["--checkpoint", f"act={tmp_path}", "--controllers", "checkpoint", "--out", str(tmp_path / "e")])
    assert "is a folder without config.json and model.safetensors" in str(refused.value.code)
    shutil.rmtree(tmp_path / "e", ignore_errors=True)


def test_evaluate_refuses_a_lerobot_policy_on_several_envs_or_trimmed(tmp_path):
    for name in ("config.json", "model.safetensors"):
        (tmp_path / name).write_text("{}")  # told apart by its files; refused before anything is loaded
    for flags in (["--trim"], ["--num-envs", "2"]):
        with pytest.raises(SystemExit) as refused:
            evaluate.main(["--checkpoint", f"act={tmp_path}", *flags, "--out", str(tmp_path / "e")])
        assert "acts on one local env and has no rest point to trim" in str(refused.value.code)
