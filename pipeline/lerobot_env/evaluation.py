"""lerobot's own evaluation (``lerobot.scripts.lerobot_eval.eval_policy``: its env factory, policy
factory, processors and rollout) of a ``pretrained_model`` folder on ``LeRobotServoEnv``, with the
episodes' final pixel errors that ``LeRobotServoEnv.episodes`` logs, summarised as
``pipeline.rollout.summarize`` summarises ours."""

from pathlib import Path

import numpy as np
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.envs.utils import close_envs
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.scripts.lerobot_eval import eval_policy

from pipeline.lerobot_env.config import UR5eServoEnvConfig


def lerobot_eval(path: str | Path, num_episodes: int, seed_offset: int, **env_settings) -> dict:
    """Evaluate the policy at ``path`` on ``num_episodes`` seeds from ``seed_offset`` (one env).

    Returns lerobot's ``pc_success`` and per-episode successes beside ``success_rate``,
    ``median_final_px_error`` and ``median_steps_to_threshold`` from the env's log of the same episodes."""
    env_cfg = UR5eServoEnvConfig(**env_settings)
    envs = make_env(env_cfg, n_envs=1)
    vec = envs[env_cfg.type][0]
    policy_cfg = PreTrainedConfig.from_pretrained(path)
    policy_cfg.pretrained_path, policy_cfg.device = Path(path), "cpu"
    try:
        policy = make_policy(policy_cfg, env_cfg=env_cfg)
        preprocessor, postprocessor = make_pre_post_processors(
            policy_cfg, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": "cpu"}})
        env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy_cfg)
        info = eval_policy(vec, policy, env_pre, env_post, preprocessor, postprocessor, n_episodes=num_episodes,
                           start_seed=seed_offset)
        logged = {e["seed"]: e for e in vec.envs[0].unwrapped.episodes if e["seed"] is not None}
    finally:
        close_envs(envs)
    per_episode = info["per_episode"]
    episodes = [logged[e["seed"]] for e in per_episode]
    steps = [e["steps_to_threshold"] for e in episodes if e["steps_to_threshold"] is not None]
    return dict(episodes=len(episodes), pc_success=info["aggregated"]["pc_success"],
                success_rate=float(np.mean([e["success"] for e in episodes])),
                median_final_px_error=float(np.median([e["final_px_error"] for e in episodes])),
                median_steps_to_threshold=float(np.median(steps)) if steps else None,
                lerobot_successes={int(e["seed"]): bool(e["success"]) for e in per_episode},
                eval_s=info["aggregated"].get("eval_s"))
