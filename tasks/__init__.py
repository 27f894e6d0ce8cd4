"""Simulator side: the UR5e wrist-camera agent and the visual-servo task.

Importing this package registers ``ur5e_wrist_cam`` (agent) and ``UR5eVisualServo-v1`` (task)
with ManiSkill, so ``gym.make("UR5eVisualServo-v1")`` works afterwards.
"""

from tasks.ur5e import UR5eWristCam  # noqa: F401  (registers the agent)
from tasks.variants import VARIANT_CONFIGS, VARIANTS, Variant, VariantConfig  # noqa: F401
from tasks.visual_servo import UR5eVisualServoEnv  # noqa: F401  (registers the task)

ENV_ID = "UR5eVisualServo-v1"
