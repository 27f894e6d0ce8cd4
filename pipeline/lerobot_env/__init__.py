"""The servo task the way lerobot's simulation benchmarks (gym_pusht, gym_aloha) are packaged.

Importing this package registers the gymnasium env ``ur5e_servo/UR5eVisualServo-v1``
(``env.LeRobotServoEnv``) and the lerobot ``EnvConfig`` type ``ur5e_servo``
(``config.UR5eServoEnvConfig``), offline (no Hub), so that lerobot's own evaluation builds it::

    lerobot-eval --env.discover_packages_path=pipeline.lerobot_env --env.type=ur5e_servo \\
        --env.image_size=64 --policy.path=outputs/train/act/checkpoints/last/pretrained_model \\
        --eval.n_episodes=100 --eval.batch_size=1 --seed=1000000 --policy.device=cpu
"""

import gymnasium as gym

from pipeline.lerobot_env.config import GYM_ID, UR5eServoEnvConfig
from pipeline.lerobot_env.env import LeRobotServoEnv, lerobot_observation, resize_image

if GYM_ID not in gym.registry:
    gym.register(GYM_ID, entry_point=LeRobotServoEnv, max_episode_steps=LeRobotServoEnv.MAX_EPISODE_STEPS)

__all__ = ["GYM_ID", "LeRobotServoEnv", "UR5eServoEnvConfig", "lerobot_observation", "resize_image"]
