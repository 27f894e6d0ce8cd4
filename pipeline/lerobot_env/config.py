"""The lerobot ``EnvConfig`` of the servo task, type ``ur5e_servo`` (``lerobot-eval --env.type=ur5e_servo``)."""

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from pipeline.data.schema import FPS, action_names, default_state_names
from tasks.ur5e import WRIST_CAMERA_SIZE
from tasks.visual_servo import variant_action_dim

GYM_ID = "ur5e_servo/UR5eVisualServo-v1"


@EnvConfig.register_subclass("ur5e_servo")
@dataclass
class UR5eServoEnvConfig(EnvConfig):
    """What ``lerobot-eval`` builds: ``LeRobotServoEnv`` (``pipeline.lerobot_env.env``) with these settings.
    ``image_size`` must be the size of the images the policy was trained on (px)."""

    task: str | None = "UR5eVisualServo-v1"
    fps: int = FPS
    variant: str = "default"
    matcher: str | None = None
    history: int = 0
    relocalise: int | None = None
    image_size: int = WRIST_CAMERA_SIZE
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=lambda: {
        ACTION: ACTION, "agent_pos": OBS_STATE,
        "pixels/wrist": f"{OBS_IMAGES}.wrist", "pixels/goal": f"{OBS_IMAGES}.goal"})

    def __post_init__(self):
        axes = variant_action_dim(self.variant)
        image = PolicyFeature(type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3))
        self.features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(len(action_names(axes)),)),
                         "agent_pos": PolicyFeature(type=FeatureType.STATE,
                                                    shape=(len(default_state_names(axes, self.history)),)),
                         "pixels/wrist": image, "pixels/goal": image}

    @property
    def package_name(self) -> str:
        return "pipeline.lerobot_env"

    @property
    def gym_id(self) -> str:
        return GYM_ID

    @property
    def gym_kwargs(self) -> dict:
        return dict(variant=self.variant, matcher=self.matcher, history=self.history, relocalise=self.relocalise,
                    image_size=self.image_size)
