"""The LeRobot v3 schema of the visual-servo demonstrations, version 2 (see datasets/README.md).

One frame = one control step t: the observation *before* the action (wrist image, goal image,
policy state s(t)), the privileged truth, the action a(t) taken in it, and what the step returned
(``next.reward``, ``next.done``, ``next.truncated``, ``next.success``). The terminal observation
after the last action is not stored (LeRobot's ``next.*`` convention).

What a lerobot policy is fed: lerobot makes every ``observation.*`` column an input feature (and
``observation.environment_state`` an environment-state input) unless the policy names its inputs,
so the truth lives outside ``observation.*`` (``TRUTH_KEY``, schema 2); version 1 kept it in
``observation.environment_state`` and had no goal image (``schema_version``).

Frames and units: the world frame is the robot base frame (z up, metres); errors are in the
image, normalised by the half image size (128 px), x to the right and y down; actions are the
``camera_optical`` frame's linear velocity (x right in the image, y down, z along the optical
axis) divided by ``UR5eWristCam.MAX_SPEED`` (0.05 m/s), in [-1, 1].
"""

import numpy as np

from tasks.ur5e import WRIST_CAMERA_SIZE
from tasks.visual_servo import wrist_rgb

FPS = 10
"""Control rate of UR5eVisualServo-v1 (Hz); one frame per control step."""
ROBOT_TYPE = "ur5e_wrist_cam"
DEFAULT_TASK = "Move the wrist camera until the template's object is centred in the image."
IMAGE_KEY = "observation.images.wrist"
GOAL_IMAGE_KEY = "observation.images.goal"
"""The wrist image at the goal pose, the same in every frame of an episode; the template is its
``tasks.visual_servo.TEMPLATE_BOX`` crop."""
TRUTH_KEY = "truth.state"
"""Privileged truth (``TRUTH_NAMES``): outside ``observation.*``, so no lerobot policy takes it as input."""
SCHEMA_VERSION = 2
LEGACY_TRUTH_KEY = "observation.environment_state"
"""Where schema 1 kept the truth (an input of every lerobot policy trained on it)."""

ACTION_NAMES = ("v_x", "v_y", "v_z")
TRUTH_NAMES = (
    "true_error_x", "true_error_y",
    "target_x", "target_y", "target_z",
    "camera_x", "camera_y", "camera_z",
    "goal_camera_x", "goal_camera_y", "goal_camera_z",
)


def action_names(num_axes: int) -> list[str]:
    """Names of the action components for 2 (v_x, v_y) or 3 (v_x, v_y, v_z) axes."""
    if num_axes not in (2, 3):
        raise ValueError(f"num_axes must be 2 or 3, got {num_axes}")
    return list(ACTION_NAMES[:num_axes])


def default_state_names(num_axes: int, history: int = 0) -> list[str]:
    """s(t) = (e_x, e_y, gamma, a(t-1)): matched error, NCC peak score, previous action; with 3 axes
    also the scale error e_s after gamma (``ServoStateWrapper``). With ``history`` = k the state stacks
    s(t-k), ..., s(t-1), s(t), oldest first; a past entry is named ``<name>@t-<j>``."""
    step = ["e_x", "e_y", "gamma"] + ["e_s"] * (num_axes == 3) + [f"a_prev_{n[2:]}" for n in action_names(num_axes)]
    return [f"{name}@t-{j}" for j in range(history, 0, -1) for name in step] + step


def servo_features(num_axes: int = 2, state_names: list[str] | None = None,
                   image_size: int = WRIST_CAMERA_SIZE) -> dict[str, dict]:
    """The ``features`` dict for ``LeRobotDataset.create`` (dtype, shape, names per column)."""
    state_names = list(state_names or default_state_names(num_axes))
    flag = {"dtype": "bool", "shape": (1,), "names": None}
    image = {"dtype": "video", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]}
    return {
        IMAGE_KEY: dict(image),
        GOAL_IMAGE_KEY: dict(image),
        "observation.state": {"dtype": "float32", "shape": (len(state_names),), "names": state_names},
        TRUTH_KEY: {"dtype": "float32", "shape": (len(TRUTH_NAMES),), "names": list(TRUTH_NAMES)},
        "action": {"dtype": "float32", "shape": (num_axes,), "names": action_names(num_axes)},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": dict(flag),
        "next.truncated": dict(flag),
        "next.success": dict(flag),
    }


def _row(x, i: int) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)[i]


def truth_from_obs(obs: dict, env_index: int = 0) -> np.ndarray:
    """(11,) float32 privileged truth of one env from a UR5eVisualServo-v1 observation, ordered as
    ``TRUTH_NAMES``: true error (normalised), target centre, camera_optical position and
    goal camera position (world frame, m)."""
    extra = obs["extra"]
    return np.concatenate([
        _row(extra["true_error"], env_index)[:2],
        _row(extra["target_pose"], env_index)[:3],
        _row(extra["camera_pose"], env_index)[:3],
        _row(extra["goal_camera_pose"], env_index)[:3],
    ]).astype(np.float32)


def wrist_image_from_obs(obs: dict, env_index: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 wrist-camera image of one env."""
    return _row(wrist_rgb(obs), env_index).astype(np.uint8)


def goal_image_from_obs(obs: dict, env_index: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 goal image of one env (the wrist image at the goal pose, fixed at reset)."""
    return _row(obs["extra"]["goal_image"], env_index).astype(np.uint8)


def schema_version(features: dict) -> int:
    """The schema version of a dataset's ``features`` (``info.json``): 1 with the truth under
    ``observation.environment_state``, else 2."""
    return 1 if LEGACY_TRUTH_KEY in features else SCHEMA_VERSION


def legacy_schema_problem(root, features: dict, variant: str = "default") -> str | None:
    """Why the dataset at ``root`` (its ``features``) cannot be used, with the command that records it
    again, or None for the current schema."""
    if schema_version(features) == SCHEMA_VERSION:
        return None
    return (f"{root} has dataset schema 1 (the truth in {LEGACY_TRUTH_KEY}, which lerobot feeds to its "
            f"policies, and no {GOAL_IMAGE_KEY}); record it again: python scripts/collect_demos.py "
            f"--variant {variant} --root {root} --overwrite")
