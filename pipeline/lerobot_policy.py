"""A lerobot policy (a ``lerobot-train`` ``pretrained_model`` folder) as a controller of the servo env.

The policy sees what lerobot's own evaluation feeds it on ``pipeline.lerobot_env`` (the same
``lerobot_observation`` through lerobot's ``preprocess_observation``, its saved pre- and
post-processors, ``select_action``), so both entry points act alike on the same seeds. Its images
are resized to the size its config's input features name.
"""

from pathlib import Path

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.utils import preprocess_observation
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.utils.constants import OBS_STATE

from pipeline.data.schema import DEFAULT_TASK, IMAGE_KEY
from pipeline.lerobot_env import lerobot_observation
from tasks.ur5e import WRIST_CAMERA_SIZE

PRETRAINED_FILES = ("config.json", "model.safetensors")
"""What tells a lerobot ``pretrained_model`` folder apart (``is_lerobot_checkpoint``)."""


def is_lerobot_checkpoint(path: str | Path) -> bool:
    """Whether ``path`` is a folder holding a lerobot policy (``PRETRAINED_FILES``)."""
    return Path(path).is_dir() and all((Path(path) / name).is_file() for name in PRETRAINED_FILES)


class LeRobotPolicy:
    """``policy(obs) -> (1, action_dim)`` actions of a lerobot policy on the servo env (one env:
    lerobot policies keep one action queue); ``reset`` empties the queue at each episode's start.

    Raises ``ValueError`` (one line) where the policy's inputs or actions do not fit ``env``."""

    def __init__(self, path: str | Path, env, device: str = "cpu"):
        if getattr(env.unwrapped, "num_envs", 1) != 1:
            raise ValueError(f"{path} is a lerobot policy, which acts on one env at a time: pass --num-envs 1")
        config = PreTrainedConfig.from_pretrained(path)
        config.device = device
        self.policy = get_policy_class(config.type).from_pretrained(path, config=config).eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            config, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": device}})
        inputs = config.input_features
        if IMAGE_KEY not in inputs and OBS_STATE not in inputs:
            raise ValueError(f"{path} takes neither {IMAGE_KEY} nor {OBS_STATE}: not a policy of this task's datasets")
        self.image_size = inputs[IMAGE_KEY].shape[-1] if IMAGE_KEY in inputs else WRIST_CAMERA_SIZE
        state_size, env_state = (inputs[OBS_STATE].shape[0] if OBS_STATE in inputs else None,
                                 env.single_state_space.shape[0])
        action_dim, env_actions = config.output_features["action"].shape[0], env.unwrapped.single_action_space.shape[0]
        if state_size not in (None, env_state) or action_dim != env_actions:
            raise ValueError(f"{path} takes a {state_size}-entry state and gives {action_dim} actions, this env has "
                             f"{env_state} and {env_actions}: evaluate it with the --variant / --history of its demos")

    def reset(self, env_indices=None, seeds=None) -> None:
        self.policy.reset()

    def __call__(self, obs: dict) -> torch.Tensor:
        batch = preprocess_observation(lerobot_observation(obs, self.image_size))
        batch["task"] = [DEFAULT_TASK]  # what lerobot's rollout reads from the env
        with torch.inference_mode():
            action = self.policy.select_action(self.preprocessor(batch))
        return self.postprocessor(action).cpu().float()
