"""The UR5e with a flange-mounted wrist camera, as a ManiSkill agent.

Kinematics, limits and frames come from ``assets/ur5e_wrist_cam.urdf`` (built from the
published UR5e DH parameters), the same file the mink/MuJoCo expert loads.
"""

from pathlib import Path

import numpy as np
import sapien
from mani_skill.agents.base_agent import BaseAgent, Keyframe
from mani_skill.agents.controllers import PDJointPosControllerConfig
from mani_skill.agents.registration import register_agent
from mani_skill.sensors.camera import CameraConfig

from tasks.controller import ToolVelocityControllerConfig

UR5E_URDF = Path(__file__).resolve().parent / "assets" / "ur5e_wrist_cam.urdf"
JOINT_NAMES = [f"{n}_joint" for n in ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")]
CAMERA_OPTICAL_LINK = "camera_optical"
CAMERA_MOUNT_LINK = "camera_link"
# Camera 0.30 m above the table at (0.45, 0, 0.30) in the base frame, looking straight down;
# image x = base -y, image y = base -x (the robot's base is at the top of the image).
HOME_QPOS = np.array([2.84086, -1.63451, 2.06042, -1.99671, -1.57080, -0.30073])
HOME_CAMERA_HEIGHT = 0.30
"""Height (m) of the camera_optical frame above the table (z = 0) at HOME_QPOS."""
UR5E_A2, UR5E_A3 = -0.425, -0.3922
"""Upper-arm and forearm lengths (m; DH a2, a3, as in the URDF)."""
WRIST_CAMERA_UID = "wrist"
WRIST_CAMERA_SIZE = 256
WRIST_CAMERA_FOV = np.deg2rad(60.0)
OPTICAL_TO_CAMERA_LINK = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
"""Rotation of ``camera_link`` (SAPIEN camera axes: x forward, y left, z up) in ``camera_optical``
(OpenCV axes), as the URDF's rpy (pi/2, -pi/2, 0); columns = camera_link's axes."""


def camera_height_qpos(height: float) -> np.ndarray:
    """Joint positions (rad) that put the camera at the home camera's xy and orientation but
    ``height`` m above the table (``camera_height_qpos(HOME_CAMERA_HEIGHT)`` is HOME_QPOS).

    Shoulder, elbow and wrist-1 axes are parallel and horizontal, so the wrist-1 origin moves in the
    arm's vertical plane: (r, z) = (a2 cos q2 + a3 cos(q2+q3), a2 sin q2 + a3 sin(q2+q3)) about the
    shoulder. Keeping q2+q3+q4 fixed keeps everything after wrist 1 rigidly translated, so the
    camera rises by exactly dz when that point does; r is kept, and the elbow keeps its side."""
    q = HOME_QPOS.astype(np.float64).copy()
    a2, a3 = UR5E_A2, UR5E_A3
    r = a2 * np.cos(q[1]) + a3 * np.cos(q[1] + q[2])
    z = a2 * np.sin(q[1]) + a3 * np.sin(q[1] + q[2]) + (height - HOME_CAMERA_HEIGHT)
    c3 = (r * r + z * z - a2 * a2 - a3 * a3) / (2 * a2 * a3)
    if abs(c3) > 1:
        raise ValueError(f"camera height {height} m is out of the arm's reach")
    s3 = np.sign(np.sin(q[2])) * np.sqrt(1 - c3 * c3)
    q3 = np.arctan2(s3, c3)
    q2 = np.arctan2(z, r) - np.arctan2(a3 * s3, a2 + a3 * c3)
    wrap = lambda angle, near: near + (angle - near + np.pi) % (2 * np.pi) - np.pi
    q2, q3 = wrap(q2, q[1]), wrap(q3, q[2])
    q[3] = q[1] + q[2] + q[3] - q2 - q3
    q[1], q[2] = q2, q3
    return q


@register_agent()
class UR5eWristCam(BaseAgent):
    uid = "ur5e_wrist_cam"
    urdf_path = str(UR5E_URDF)
    urdf_config = dict()
    fix_root_link = True
    disable_self_collisions = True
    keyframes = dict(home=Keyframe(pose=sapien.Pose(), qpos=HOME_QPOS))

    STIFFNESS = 3000.0
    DAMPING = 300.0
    FORCE_LIMIT = [150.0, 150.0, 150.0, 28.0, 28.0, 28.0]
    MAX_SPEED = 0.05
    """Camera speed (m/s) for a unit action."""

    def __init__(self, *args, **kwargs):
        self.wrist_camera_mount = None
        """(batched local pose on ``camera_link``, per-env fovy in rad) of the wrist camera, or None
        (identity, WRIST_CAMERA_FOV); the task sets it before ManiSkill builds the sensors (uncalibrated
        variants)."""
        super().__init__(*args, **kwargs)

    @property
    def _controller_configs(self):
        def tool_velocity(num_axes: int) -> ToolVelocityControllerConfig:
            return ToolVelocityControllerConfig(
                joint_names=JOINT_NAMES, pos_lower=-1.0, pos_upper=1.0,
                stiffness=self.STIFFNESS, damping=self.DAMPING, force_limit=self.FORCE_LIMIT,
                ee_link=CAMERA_OPTICAL_LINK, urdf_path=self.urdf_path, normalize_action=False,
                max_speed=self.MAX_SPEED, num_axes=num_axes,
            )

        joint_position = PDJointPosControllerConfig(
            JOINT_NAMES, lower=None, upper=None, stiffness=self.STIFFNESS, damping=self.DAMPING,
            force_limit=self.FORCE_LIMIT, normalize_action=False,
        )
        return dict(pd_tool_vel=tool_velocity(2), pd_tool_vel_z=tool_velocity(3), pd_joint_pos=joint_position)

    @property
    def _sensor_configs(self):
        pose, fov = self.wrist_camera_mount or (sapien.Pose(), WRIST_CAMERA_FOV)
        return [CameraConfig(
            uid=WRIST_CAMERA_UID, pose=pose, width=WRIST_CAMERA_SIZE, height=WRIST_CAMERA_SIZE,
            fov=fov, near=0.01, far=3.0, mount=self.robot.links_map[CAMERA_MOUNT_LINK],
        )]
