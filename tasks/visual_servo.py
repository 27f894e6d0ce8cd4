"""UR5eVisualServo-v1: eye-in-hand visual servoing to a single template (paper section 4).

**Scene.** A table (top at z = 0 in the robot base frame), one target and ``num_distractors``
distractors. Objects are kinematic (they never move by themselves). With
``reconfiguration_freq=1`` (the default) kinds, sizes, colours and textures are re-drawn every
episode. *Flat scenes*: a uniform table; each object a box, sphere, upright cylinder or lying
capsule with random size (1.6-4 cm, so that the target fits its 32x32 px template at the working
height) and random saturated colour; with probability ``same_colour_prob`` a distractor copies the
target's colour. *Textured scenes*: below.

**Episode.**
1. Template phase: the robot is at ``HOME_QPOS`` (camera 0.30 m above the table, looking
   straight down). The whole layout is translated so that the target lies exactly under the
   optical centre (on the true optical axis where the mount is drawn) - the view the camera would
   have at the goal pose above the target - and rendered under nominal lighting without clutter.
   ``goal_image`` is that picture and ``template`` its 32x32 crop around the image centre. The
   goal camera pose is the home pose translated horizontally by the opposite of that shift.
2. Servo phase: the layout goes back to its sampled place (target within +-the variant's target
   half range, distractors within +-its spawn half range of the point under the home camera, so
   all start in view), the light direction, brightness and diffuse coefficient are randomised,
   and, where the variant says so, the start height is drawn and the clutter laid out.

**Action.** Camera-frame velocity (v_x, v_y) in [-1, 1]^2 (optionally v_z: ``control_mode=
"pd_tool_vel_z"``), scaled to ``UR5eWristCam.MAX_SPEED`` m/s. Out-of-range values are clipped;
NaN/inf or a wrongly shaped action raises ``ValueError``.

**Errors and reward.** Pixel coordinates are continuous, origin at the top-left corner of the
image, so pixel (i, j) covers [j, j+1) x [i, i+1). The true error is the projected target centre
minus the desired point (the image centre, where the target sits in the goal image), divided by
the half image size (128 px), all on the true camera. ``within_threshold``: ||e|| < E_THRESH (0.1)
and, in the variants with a height condition, |camera z - goal z| < HEIGHT_TOL (1 cm). Reward
(Eq. 4 with its sign fixed): -1 unless within threshold with the target in view, else 0. Early
termination (``fail``): target centre out of view for OUT_OF_VIEW_STEPS consecutive steps, or the
camera leaves the workspace box; the final reward then makes the episode's return exactly
FAIL_RETURN (-200). Horizon 200 steps (10 Hz control). ``info["height_error"]`` is camera z -
goal z (m) in every variant.

**Success.** ``within_threshold`` has held for the last SUCCESS_HOLD_STEPS (10) steps; the episode
then terminates (so "the last 10 steps of the episode" are the held ones).

**Variants** (``gym.make(ENV_ID, variant=...)``; their settings: ``tasks.variants.VARIANT_CONFIGS``).
- ``default``: flat scenes; the servo phase starts at the home pose; target and distractors within
  +-0.11 m; calibrated camera; action (v_x, v_y); success on ||e|| alone.
- ``realistic``: textured scenes with ``num_clutter`` (3) clutter strips; the servo phase starts
  with the camera straight above its home point at a height drawn from START_HEIGHT_RANGE
  (0.22-0.42 m), so the target appears 0.7-1.4x the template's size (goal and template stay at
  HOME_CAMERA_HEIGHT, 0.30 m); objects within +-0.10 m (in view from the lowest start);
  calibrated camera; action (v_x, v_y, v_z); success also needs the goal height.
  ``extra`` adds ``height_error``, ``start_height``, ``occluder_cover`` and ``object_textures``.
- ``uncalibrated``: the default variant with a camera mount drawn per episode (below); the target
  within +-0.075 m so that it starts in view for every mount. ``extra`` adds ``camera_mount``.
- ``hard``: the realistic variant with the uncalibrated variant's mount; the target within
  +-0.05 m. ``extra`` adds both variants' entries.

**Textured scenes** (``realistic``, ``hard``).
- Table top textured with a photograph (scikit-image's brick, gravel, grass, coffee wood) or a
  procedural pattern (noise, stripes), tinted, repeated (mirrored) every 0.45-0.7 m from a random
  offset; it moves with the layout in the template phase (a textured table is not translation
  invariant).
- Objects are box, sphere, cylinder, capsule or ``card`` (a flat 2.2-3.6 cm card lying on the
  table), each textured with a crop of a real photograph or a noise/stripes/checkers pattern
  (``tasks/textures.py``) under a mild random tint (grey photographs: a saturated paint); each
  distractor takes, with probability SAME_FAMILY_PROB, another texture of the target's family
  (same photograph or pattern kind).
- ``num_clutter`` flat strips (clutter) appear in the servo phase only (the template shows the
  target unoccluded): with probability OCCLUDER_PROB the first one lies across the target,
  covering OCCLUDER_COVER_RANGE of its footprint's diameter (``extra/occluder_cover``); the others
  lie on free table space.

**Camera mount** (``uncalibrated``, ``hard``). The action is a velocity of the *nominal* camera
frame ``camera_optical``, which is the tool flange's frame translated along the tool axis (same
axes), i.e. a flange-frame velocity; the controller is unchanged. The camera really mounted there
differs from that frame per episode:
- rotated about its optical axis by psi ~ U(MOUNT_PSI_RANGE) (default +-180 deg): the true image
  x axis points along (cos psi, sin psi, 0) of the nominal frame;
- tilted by tau ~ U(0, MOUNT_TILT_MAX) (3 deg) about the axis (cos phi, sin phi, 0), phi ~
  U(-180, 180) deg; true optical frame = nominal frame @ R_tilt @ R_z(psi) (no translation);
- with focal length k * f_nominal, k ~ U(FOCAL_FACTOR_RANGE) (0.8-1.25; the field of view shrinks
  for k > 1), principal point at the image centre.
None of these is in the policy's state; ``extra["camera_mount"]`` and ``env.camera_mount`` hold
(psi deg, tau deg, phi deg, k) per env for evaluation. The true error, the out-of-view rule, the
reward and success use the true camera; the goal camera pose is where the flange has to go. The
mount is drawn at reconfiguration (ManiSkill's cameras take their pose and field of view there),
from its own random stream of the episode seed: on the CPU backend (``reconfiguration_freq=1``)
every episode gets its own mount; on the GPU backend every parallel scene keeps the mount drawn
at load time, as its objects.
"""

from typing import Any

import gymnasium as gym
import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.envs.utils.randomization.batched_rng import BatchedRNG
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import common
from mani_skill.utils.geometry.rotation_conversions import matrix_to_quaternion, quaternion_to_matrix
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Pose
from mani_skill.utils.structs.types import SimConfig

from tasks.scenes import OBJECT_KINDS, clutter_parking  # noqa: F401  (OBJECT_KINDS: re-exported)
from tasks.ur5e import (CAMERA_OPTICAL_LINK, HOME_QPOS, OPTICAL_TO_CAMERA_LINK, WRIST_CAMERA_FOV, WRIST_CAMERA_SIZE,
                        WRIST_CAMERA_UID, UR5eWristCam, camera_height_qpos)
from tasks.variants import (CONTROL_MODES, REALISTIC_SCENE_VARIANTS, UNCALIBRATED_VARIANTS,  # noqa: F401  (re-exported)
                            VARIANT_CONFIGS, VARIANTS, MountDraw, Variant, VariantConfig, variant_action_dim)

TEMPLATE_SIZE = 32
TEMPLATE_BOX = (WRIST_CAMERA_SIZE // 2 - TEMPLATE_SIZE // 2,) * 2 + (TEMPLATE_SIZE,) * 2
"""(x, y, w, h) px of the template in the goal image: its centre crop."""
CONTROL_FREQ = 10
"""Control steps per second (Hz); the physics runs at 100 Hz."""


def wrist_rgb(obs: dict) -> torch.Tensor:
    """(N, H, W, 3) uint8 wrist-camera images of a (batched) task observation."""
    return obs["sensor_data"][WRIST_CAMERA_UID]["rgb"]


def camera_intrinsics(size: int = WRIST_CAMERA_SIZE, fov: float = WRIST_CAMERA_FOV) -> np.ndarray:
    """3x3 pinhole matrix (pixels) of the wrist camera, principal point at the image centre."""
    f = (size / 2) / np.tan(fov / 2)
    return np.array([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]])


def project_to_camera(points: torch.Tensor, camera_pose: Pose, intrinsics: torch.Tensor):
    """World points (N, 3) -> (pixels (N, 2), depth (N,) in metres along the optical axis).

    ``camera_pose`` is the world pose of the camera's optical frame (OpenCV convention);
    ``intrinsics`` is one 3x3 pinhole matrix (pixels) or one per point (N, 3, 3)."""
    rotation = quaternion_to_matrix(camera_pose.q)  # camera -> world
    in_camera = torch.einsum("nji,nj->ni", rotation, points - camera_pose.p)
    depth = in_camera[:, 2]
    pinhole = "ij,nj->ni" if intrinsics.dim() == 2 else "nij,nj->ni"
    uv = torch.einsum(pinhole, intrinsics, in_camera)[:, :2] / depth.clamp(min=1e-6)[:, None]
    return uv, depth


def mount_rotation(psi: float, tilt: float, tilt_azimuth: float) -> np.ndarray:
    """3x3 rotation (radians in) of the true optical frame in the nominal one: R_tilt @ R_z(psi),
    R_tilt a rotation by ``tilt`` about (cos tilt_azimuth, sin tilt_azimuth, 0)."""
    c, s = np.cos(psi), np.sin(psi)
    spin = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    axis = np.array([np.cos(tilt_azimuth), np.sin(tilt_azimuth), 0.0])
    cross = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    tilt_matrix = np.eye(3) + np.sin(tilt) * cross + (1 - np.cos(tilt)) * cross @ cross  # Rodrigues
    return tilt_matrix @ spin


class CalibratedCamera:
    """The wrist camera is the ``camera_optical`` frame with the nominal intrinsics."""

    calibrated = True
    mount_draws = None
    """No drawn mount."""

    def __init__(self, env: "UR5eVisualServoEnv"):
        self.env = env

    def install(self, seeds):
        """Nothing to draw: the agent's default wrist camera is the true one."""

    def true_camera(self) -> tuple[Pose, torch.Tensor]:
        """World pose of the true optical frame (OpenCV convention) and its 3x3 intrinsics (px)."""
        return self.env.camera_pose(), self.env.intrinsics

    def template_aim_xy(self, env_idx: torch.Tensor) -> torch.Tensor:
        """(len(env_idx), 2) xy (m) where the template phase puts the reset envs' targets: under the
        home camera's optical centre."""
        aim = torch.as_tensor(self.env.home_ground_xy(), device=self.env.device).float()
        return aim.expand(len(env_idx), 2)

    def extra(self) -> dict:
        """No observation entries of its own."""
        return {}


class UncalibratedCamera:
    """The wrist camera is mounted off ``camera_optical`` (rotated, tilted, another focal length)
    by a per-env draw of ``mount``, made at reconfiguration."""

    calibrated = False

    def __init__(self, env: "UR5eVisualServoEnv", mount: MountDraw):
        self.env = env
        self.mount = mount
        self.mount_draws: torch.Tensor | None = None
        """(num_envs, 4) float: psi (deg), tilt (deg), tilt azimuth (deg), focal factor."""
        self._pose: Pose | None = None
        """Batched pose of the true optical frame in ``camera_optical``."""
        self._intrinsics: torch.Tensor | None = None
        """(num_envs, 3, 3) true intrinsics (px)."""

    def install(self, seeds):
        """Draw each env's mount from its own stream of its episode seed (``seeds``, one per env), and
        hand the wrist camera's pose on ``camera_link`` and its field of view to the agent, whose
        sensor config ManiSkill reads after ``_load_scene``."""
        env = self.env
        draws = np.stack([self.mount.sample(seed) for seed in seeds])
        rotations = np.stack([mount_rotation(*np.deg2rad(d[:3])) for d in draws])  # true optical in nominal optical
        sapien_axes = OPTICAL_TO_CAMERA_LINK  # camera_link (SAPIEN camera axes) in camera_optical
        local = np.einsum("ji,njk,kl->nil", sapien_axes, rotations, sapien_axes)  # camera in camera_link
        focal = draws[:, 3] * camera_intrinsics()[0, 0]
        self.mount_draws = common.to_tensor(draws, device=env.device).float()
        self._pose = Pose.create_from_pq(
            torch.zeros(env.num_envs, 3), matrix_to_quaternion(torch.as_tensor(rotations)).float(), device=env.device)
        intrinsics = np.tile(camera_intrinsics(), (env.num_envs, 1, 1))
        intrinsics[:, 0, 0] = intrinsics[:, 1, 1] = focal
        self._intrinsics = common.to_tensor(intrinsics, device=env.device).float()
        env.agent.wrist_camera_mount = (
            Pose.create_from_pq(torch.zeros(env.num_envs, 3), matrix_to_quaternion(torch.as_tensor(local)).float()),
            [float(2 * np.arctan(WRIST_CAMERA_SIZE / 2 / f)) for f in focal])

    def true_camera(self) -> tuple[Pose, torch.Tensor]:
        """World pose of the true optical frame (OpenCV convention) and its (num_envs, 3, 3) intrinsics (px)."""
        return self.env.camera_pose() * self._pose, self._intrinsics

    def template_aim_xy(self, env_idx: torch.Tensor) -> torch.Tensor:
        """(len(env_idx), 2) xy (m) where the true optical axis meets the horizontal plane through the
        reset envs' target centres (at rest): the template phase puts the targets there."""
        camera, _ = self.true_camera()
        axis = quaternion_to_matrix(camera.q[env_idx])[:, :, 2]
        origin = camera.p[env_idx]
        depth = (self.env.object_rest_z[env_idx, 0] - origin[:, 2]) / axis[:, 2]
        return origin[:, :2] + depth[:, None] * axis[:, :2]

    def extra(self) -> dict:
        """``camera_mount``: the drawn mount (cloned)."""
        return dict(camera_mount=self.mount_draws.clone())


@register_env("UR5eVisualServo-v1", max_episode_steps=200)
class UR5eVisualServoEnv(BaseEnv):
    """The task; ``variant`` picks a ``VariantConfig`` (tasks.variants), whose scene builder
    (``scene_builder``) and camera model (``camera_model``) do what differs between variants."""

    SUPPORTED_ROBOTS = ["ur5e_wrist_cam"]
    SUPPORTED_REWARD_MODES = ["dense", "none"]
    agent: UR5eWristCam

    E_THRESH = 0.1
    """Success/reward threshold on ||e|| (normalised by the half image size)."""
    OUT_OF_VIEW_STEPS = 10
    SUCCESS_HOLD_STEPS = 10
    FAIL_RETURN = -200.0
    HORIZON = 200
    MIN_SEPARATION = 0.06
    """Minimum centre distance (m) between any two objects."""
    WORKSPACE_LOW = (0.15, -0.35, 0.12)
    WORKSPACE_HIGH = (0.75, 0.35, 0.55)
    """Box (m, base frame) the camera must stay in."""
    TABLE_COLOUR = (0.78, 0.76, 0.72)
    """Base colour of the flat scenes' table."""
    TABLE_CENTRE = (0.45, 0.0, 0.0)
    """Centre (m) of the textured scenes' table top (flat scenes: the same table, as a box below z = 0)."""
    NOMINAL_LIGHT = dict(azimuth=0.8, elevation=np.deg2rad(70.0), brightness=1.0, diffuse=0.7)
    ELEVATION_RANGE = (np.deg2rad(35.0), np.deg2rad(90.0))
    BRIGHTNESS_RANGE = (0.5, 1.5)
    DIFFUSE_RANGE = (0.3, 1.0)
    AMBIENT = 0.35
    DIRECTIONAL = 0.9
    # ---- textured scenes
    SAME_FAMILY_PROB = 0.5
    OCCLUDER_PROB = 0.5
    OCCLUDER_COVER_RANGE = (0.15, 0.4)
    """Fraction of the target footprint's diameter that an occluding strip covers."""
    TABLE_TILE_RANGE = (0.45, 0.7)
    """Period (m) of the table texture."""
    # ---- per-variant values, as in VARIANT_CONFIGS
    SPAWN_HALF_RANGE = VARIANT_CONFIGS["default"].spawn_half_range
    """Objects are spawned within +-this (m) of the table point under the home camera (flat scenes)."""
    REALISTIC_SPAWN_HALF_RANGE = VARIANT_CONFIGS["realistic"].spawn_half_range
    """The same on the textured scenes."""
    NUM_CLUTTER = VARIANT_CONFIGS["realistic"].num_clutter
    """Default number of clutter strips (textured scenes)."""
    START_HEIGHT_RANGE = VARIANT_CONFIGS["realistic"].start_height_range
    """Camera height (m above the table) at the start of the servo phase (realistic, hard)."""
    HEIGHT_TOL = VARIANT_CONFIGS["realistic"].height_tol
    """|camera z - goal z| (m) below which the height counts as reached (realistic, hard)."""
    MOUNT_PSI_RANGE = VARIANT_CONFIGS["uncalibrated"].mount.psi_range
    """Camera rotation about its optical axis relative to the flange (deg; uncalibrated, hard)."""
    MOUNT_TILT_MAX = VARIANT_CONFIGS["uncalibrated"].mount.tilt_max
    """Largest tilt of the optical axis off the tool axis (deg)."""
    FOCAL_FACTOR_RANGE = VARIANT_CONFIGS["uncalibrated"].mount.focal_factor_range
    """True focal length over the nominal one."""
    UNCALIBRATED_TARGET_HALF_RANGE = VARIANT_CONFIGS["uncalibrated"].target_half_range
    """Target spawn half range (m) of the uncalibrated variant (in view for every mount)."""
    HARD_TARGET_HALF_RANGE = VARIANT_CONFIGS["hard"].target_half_range
    """The same for the hard variant, from the lowest start."""

    def __init__(self, *args, robot_uids="ur5e_wrist_cam", variant: str = "default", num_distractors: int = 4,
                 same_colour_prob: float = 0.0, num_clutter: int | None = None, reconfiguration_freq=None,
                 num_envs: int = 1, obs_mode: str = "rgb", control_mode: str | None = None,
                 mount_psi_range: tuple[float, float] | None = None, mount_tilt_max: float | None = None,
                 focal_factor_range: tuple[float, float] | None = None, **kwargs):
        """``control_mode``, ``num_clutter`` and the camera-mount draws of the uncalibrated variants
        ``mount_psi_range`` (deg), ``mount_tilt_max`` (deg), ``focal_factor_range``: None takes the
        variant's own (VARIANT_CONFIGS); a degenerate range fixes the value (tests)."""
        if variant not in VARIANT_CONFIGS:
            raise ValueError(f"unknown variant {variant!r}; choose from {VARIANTS}")
        self.variant = variant
        self.variant_config: VariantConfig = VARIANT_CONFIGS[variant].with_overrides(
            control_mode=control_mode, num_clutter=num_clutter, mount_psi_range=mount_psi_range,
            mount_tilt_max=mount_tilt_max, focal_factor_range=focal_factor_range)
        """The variant's settings with this env's overrides applied."""
        if num_distractors < 0:
            raise ValueError(f"num_distractors must be >= 0, got {num_distractors}")
        if not 0.0 <= same_colour_prob <= 1.0:
            raise ValueError(f"same_colour_prob must be in [0, 1], got {same_colour_prob}")
        self.num_distractors = num_distractors
        self.same_colour_prob = same_colour_prob
        self.num_clutter = self.variant_config.num_clutter
        self.scene_builder = self.variant_config.scene(self)
        mount = self.variant_config.mount
        self.camera_model = CalibratedCamera(self) if mount is None else UncalibratedCamera(self, mount)
        if reconfiguration_freq is None:
            reconfiguration_freq = 1 if num_envs == 1 else 0
        self._intrinsics_np = camera_intrinsics()
        super().__init__(*args, robot_uids=robot_uids, reconfiguration_freq=reconfiguration_freq, num_envs=num_envs,
                         obs_mode=obs_mode, control_mode=self.variant_config.control_mode, **kwargs)

    # ------------------------------------------------------------------ configuration
    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=100, control_freq=CONTROL_FREQ)

    @property
    def _default_sensor_configs(self):
        return []

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien.Pose(p=[1.1, -0.7, 0.9])
        pose.set_rpy([0, np.deg2rad(35), np.deg2rad(145)])
        return CameraConfig("overview", pose=pose, width=512, height=512, fov=np.deg2rad(55), near=0.01, far=5)

    # ------------------------------------------------------------------ scene
    def _clear(self):
        """ManiSkill's teardown of the last scene (``BaseEnv._clear``) without its forced full
        ``gc.collect()``: that walked every Python object of the process (~450k with torch, lerobot
        and the matcher loaded) at every reset, 0.2-0.6 s per episode on a 2-core CPU, to free the old
        scene's reference cycles (ManiSkill's actor structs and the scene point at each other). The
        old SAPIEN sub-scenes are cleared and dropped here instead, so their physics and render
        resources go at once; the cycles left hold Python objects only, which the automatic
        collector frees. The GPU backend keeps ManiSkill's teardown (GPU memory goes at the collect)."""
        if self.backend.sim_backend != "physx_cpu":
            return super()._clear()
        old = self.scene
        self._close_viewer()
        self.agent = None
        self._sensors = dict()
        self._human_render_cameras = dict()
        self.scene = None
        self._hidden_objects = []
        if old is not None:
            for sub_scene in old.sub_scenes:
                sub_scene.clear()
            old.sub_scenes = []

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose())

    def _load_scene(self, options: dict):
        # ManiSkill re-seeds the episode RNG after reconfiguration, so _initialize_episode would replay
        # the same numbers: draw the objects from a separate stream of the same episode seed.
        rng = BatchedRNG.from_rngs([np.random.RandomState([int(seed), 1]) for seed in self._episode_seed])
        built = self.scene_builder.build(rng)
        self.table, self.objects, self.clutter = built.table, built.objects, built.clutter
        self.target = self.objects[0]
        self.object_kinds = common.to_tensor(built.kinds, device=self.device).long()
        self.object_colours = common.to_tensor(built.colours, device=self.device).float()
        self.object_rest_z = common.to_tensor(built.rest_z, device=self.device).float()
        """(num_envs, n_obj) height (m) of each object's centre at rest on the table."""
        self._allocate_buffers()
        self.camera_model.install(self._episode_seed)

    def _allocate_buffers(self):
        """Per-env state that _initialize_episode fills for the envs it resets (a reconfiguration
        always resets every env, so allocating here loses nothing)."""
        n, device = self.num_envs, self.device
        self.goal_image = torch.zeros(n, WRIST_CAMERA_SIZE, WRIST_CAMERA_SIZE, 3, dtype=torch.uint8, device=device)
        self.goal_camera_pose = torch.zeros(n, 7, device=device)
        self.light_params = torch.zeros(n, 4, device=device)
        self.start_height = torch.zeros(n, device=device)
        self._episode_return = torch.zeros(n, device=device)
        self._out_of_view_count = torch.zeros(n, dtype=torch.int32, device=device)
        self._in_thresh_streak = torch.zeros(n, dtype=torch.int32, device=device)

    @property
    def camera_mount(self) -> torch.Tensor | None:
        """(num_envs, 4) float: each env's drawn camera mount (psi deg, tilt deg, tilt azimuth deg,
        focal factor), as ``extra["camera_mount"]``; None where the camera is calibrated."""
        return self.camera_model.mount_draws

    def _load_lighting(self, options: dict):
        self.scene.set_ambient_light([self.AMBIENT] * 3)
        self._lights = []
        for sub_scene in self.scene.sub_scenes:
            entity = sapien.Entity()
            light = sapien.render.RenderDirectionalLightComponent()
            light.shadow = self.enable_shadow
            entity.add_component(light)
            sub_scene.add_entity(entity)
            self._lights.append(light)

    def _set_lighting(self, env_idx: torch.Tensor, params: np.ndarray):
        """params: (len(env_idx), 4) = azimuth (rad), elevation (rad), brightness, diffuse coefficient."""
        for i, (azimuth, elevation, brightness, diffuse) in zip(env_idx.tolist(), params):
            direction = [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), -np.sin(elevation)]
            self._lights[i].color = [brightness * diffuse * self.DIRECTIONAL] * 3
            self._lights[i].pose = sapien.Pose(q=sapien.math.shortest_rotation([1, 0, 0], direction))
            ambient = brightness * self.AMBIENT * (1.3 - 0.6 * diffuse)
            self.scene.sub_scenes[i].render_system.ambient_light = [ambient] * 3

    # ------------------------------------------------------------------ episode
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        """The template phase, then the servo phase, of the envs ``env_idx`` (module docstring)."""
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        n_obj = len(self.objects)
        self._set_robot(np.tile(HOME_QPOS, (b, 1)))

        xy = np.stack([self._sample_layout(r, n_obj) for r in rng.rngs]) + self.home_ground_xy()  # (b, n_obj, 2)
        yaw = rng.uniform(-np.pi, np.pi, size=n_obj)
        xy_t = common.to_tensor(xy, device=self.device).float()
        quat = common.to_tensor(np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1),
                                device=self.device).float()

        # Template phase: the layout translated so that the target is on the true optical axis.
        shift = self.camera_model.template_aim_xy(env_idx)[:, None] - xy_t[:, :1]
        self._place_objects(env_idx, xy_t + shift, quat)
        self._hide_clutter(env_idx)
        self.scene_builder.move_table(env_idx, shift[:, 0])
        nominal = self.NOMINAL_LIGHT
        self._set_lighting(env_idx, np.tile([nominal["azimuth"], nominal["elevation"], nominal["brightness"],
                                             nominal["diffuse"]], (b, 1)))
        self.goal_image[env_idx] = self._render_wrist_rgb()[env_idx]
        goal_pose = self.camera_pose().raw_pose[env_idx].clone()
        goal_pose[:, :2] -= shift[:, 0]
        self.goal_camera_pose[env_idx] = goal_pose

        # Servo phase: objects at their sampled places, randomised lighting, the variant's start.
        self._place_objects(env_idx, xy_t, quat)
        self.scene_builder.move_table(env_idx, torch.zeros_like(shift[:, 0]))
        params = np.stack([rng.uniform(0, 2 * np.pi), rng.uniform(*self.ELEVATION_RANGE),
                           rng.uniform(*self.BRIGHTNESS_RANGE), rng.uniform(*self.DIFFUSE_RANGE)], -1)
        self._set_lighting(env_idx, params)
        self.light_params[env_idx] = common.to_tensor(params, device=self.device).float()
        self._draw_start_height(env_idx, rng)
        self.scene_builder.place_clutter(env_idx, rng, xy)
        self._episode_return[env_idx] = 0
        self._out_of_view_count[env_idx] = 0
        self._in_thresh_streak[env_idx] = 0
        self.sync_gpu_state()
        self._update_truth()

    def _sample_layout(self, rng: np.random.RandomState, n_obj: int) -> np.ndarray:
        """(n_obj, 2) xy offsets (m) from the home ground point, pairwise >= MIN_SEPARATION apart; the
        target (first) within +-the variant's target half range, the others within +-its spawn half range."""
        config = self.variant_config
        placed = []
        while len(placed) < n_obj:
            half = config.target_half_range if not placed else config.spawn_half_range
            candidate = rng.uniform(-half, half, 2)
            if all(np.linalg.norm(candidate - p) >= self.MIN_SEPARATION for p in placed):
                placed.append(candidate)
        return np.stack(placed)

    def _draw_start_height(self, env_idx: torch.Tensor, rng: BatchedRNG):
        """Lift or lower the reset envs' cameras straight above their home point to a height (m above
        the table) drawn from the variant's start-height range; variants without one start at home."""
        height_range = self.variant_config.start_height_range
        if height_range is None:
            return
        heights = rng.uniform(*height_range)
        self._set_robot(np.stack([camera_height_qpos(h) for h in heights]))
        self.start_height[env_idx] = common.to_tensor(heights, device=self.device).float()

    def _place_objects(self, env_idx: torch.Tensor, xy: torch.Tensor, quat: torch.Tensor):
        """Put the reset envs' objects at rest at ``xy`` (len(env_idx), n_obj, 2) m, turned by ``quat``
        (len(env_idx), n_obj, 4) wxyz."""
        for j, obj in enumerate(self.objects):
            p = torch.cat([xy[:, j], self.object_rest_z[env_idx, j:j + 1]], -1)
            obj.set_pose(Pose.create_from_pq(p, quat[:, j]))
        self.sync_gpu_state()

    def _set_robot(self, qpos: np.ndarray):
        """Put the reset envs' arms at ``qpos`` (len(env_idx), 6) at rest; the controller's virtual
        target restarts from there."""
        self.agent.robot.set_qpos(common.to_tensor(qpos, device=self.device).float())
        self.agent.robot.set_qvel(torch.zeros(len(qpos), 6, device=self.device))
        self.agent.controller.reset()
        self.sync_gpu_state()

    def _hide_clutter(self, env_idx: torch.Tensor):
        """Park the clutter under the table (out of sight), as in the template phase."""
        for k, item in enumerate(self.clutter):
            p = torch.tensor([clutter_parking(k)], device=self.device).expand(len(env_idx), 3)
            item.set_pose(Pose.create_from_pq(p))
        self.sync_gpu_state()

    def sync_gpu_state(self):
        """GPU backend: push the poses and joint positions set since the last call into the physics
        and read the updated link poses back (no-op on the CPU backend)."""
        if not self.gpu_sim_enabled:
            return
        self.scene._gpu_apply_all()
        self.scene.px.gpu_update_articulation_kinematics()
        self.scene._gpu_fetch_all()

    def _render_wrist_rgb(self) -> torch.Tensor:
        """(num_envs, H, W, 3) uint8 wrist image of the current state (all envs are rendered)."""
        return self._get_obs_sensor_data()[WRIST_CAMERA_UID]["rgb"]

    def views_above_goal(self, heights) -> torch.Tensor:
        """(len(heights), num_envs, H, W, 3) uint8 wrist images from the goal's xy at each camera
        height (m above the table), under the episode's lighting and with its clutter, as
        benchmarks of the scale error need them (realistic scenes). The scene is moved rigidly so
        that the target is under the home camera (as in the template phase, which is the same as
        moving the camera there); scene and arm are put back afterwards (the arm at rest)."""
        if not (self.scene_builder.textured and self.camera_model.calibrated):
            raise ValueError("views_above_goal needs the 'realistic' variant (a textured table that moves with the "
                             "layout, and a calibrated camera whose goal is straight above the target)")
        actors = [*self.objects, *self.clutter, self.table]
        saved = [actor.pose.raw_pose.clone() for actor in actors]
        qpos = self.agent.robot.get_qpos().clone()
        shift = torch.as_tensor(self.home_ground_xy(), device=self.device).float() - self.target.pose.p[:, :2]
        for actor, pose in zip(actors, saved):
            moved = pose.clone()
            moved[:, :2] += shift
            actor.set_pose(Pose.create(moved))
        views = []
        for height in heights:
            self._set_robot(np.tile(camera_height_qpos(float(height)), (self.num_envs, 1)))
            views.append(self._render_wrist_rgb().clone())
        for actor, pose in zip(actors, saved):
            actor.set_pose(Pose.create(pose))
        self._set_robot(qpos.cpu().numpy())
        return torch.stack(views)

    def camera_pose(self) -> Pose:
        """World pose of the nominal camera frame ``camera_optical`` (OpenCV convention), batched."""
        return self.agent.robot.links_map[CAMERA_OPTICAL_LINK].pose

    def home_ground_xy(self) -> np.ndarray:
        """(2,) xy (m) of env 0's camera_optical origin: the table point under the home camera's
        optical centre while the arm is at (or straight above) its home pose."""
        p = self.camera_pose().p[0].cpu().numpy()
        return p[:2]

    # ------------------------------------------------------------------ truth, evaluation, reward
    @property
    def intrinsics(self) -> torch.Tensor:
        """3x3 nominal pinhole matrix (px) of the wrist camera."""
        return torch.as_tensor(self._intrinsics_np, device=self.device, dtype=torch.float32)

    def _update_truth(self):
        """Project the target centre; update the out-of-view and in-threshold counters."""
        camera = self.camera_pose()
        true_camera, intrinsics = self.camera_model.true_camera()
        uv, depth = project_to_camera(self.target.pose.p, true_camera, intrinsics)
        self._target_pixel = uv
        self._true_error = (uv - WRIST_CAMERA_SIZE / 2) / (WRIST_CAMERA_SIZE / 2)
        in_view = (depth > 0) & (uv >= 0).all(-1) & (uv < WRIST_CAMERA_SIZE).all(-1)
        self._target_in_view = in_view
        self._out_of_view_count = torch.where(in_view, 0, self._out_of_view_count + 1)
        self._height_error = camera.p[:, 2] - self.goal_camera_pose[:, 2]
        within = self._within_threshold()
        self._in_thresh_streak = torch.where(within & in_view, self._in_thresh_streak + 1, 0)
        low = torch.tensor(self.WORKSPACE_LOW, device=self.device)
        high = torch.tensor(self.WORKSPACE_HIGH, device=self.device)
        self._inside_workspace = ((camera.p >= low) & (camera.p <= high)).all(-1)

    def _within_threshold(self) -> torch.Tensor:
        """The per-step goal condition: ||e|| < E_THRESH and, where the variant has a height tolerance,
        |camera z - goal z| < that tolerance (m)."""
        within = torch.linalg.norm(self._true_error, dim=-1) < self.E_THRESH
        height_tol = self.variant_config.height_tol
        if height_tol is not None:
            within &= self._height_error.abs() < height_tol
        return within

    def _after_control_step(self):
        if self.gpu_sim_enabled:
            self.scene._gpu_fetch_all()
        self._update_truth()

    def evaluate(self) -> dict:
        error_norm = torch.linalg.norm(self._true_error, dim=-1)
        out_of_view = self._out_of_view_count >= self.OUT_OF_VIEW_STEPS
        outside = ~self._inside_workspace
        return dict(
            success=self._in_thresh_streak >= self.SUCCESS_HOLD_STEPS,
            fail=out_of_view | outside,
            target_out_of_view=out_of_view,
            outside_workspace=outside,
            true_error_norm=error_norm,
            px_error=error_norm * (WRIST_CAMERA_SIZE / 2),
            height_error=self._height_error,
            within_threshold=self._within_threshold(),
        )

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict) -> torch.Tensor:
        reward = torch.where(info["within_threshold"] & self._target_in_view, 0.0, -1.0)
        return torch.where(info["fail"], self.FAIL_RETURN - self._episode_return, reward)

    def reset(self, seed=None, options=None):
        if seed is not None:  # also seed gymnasium's own generator (``env.np_random``), as gymnasium expects
            gym.Env.reset(self, seed=int(np.atleast_1d(seed)[0]))
        return super().reset(seed=seed, options=options)

    def step(self, action):
        action = self._checked_action(action)
        obs, reward, terminated, truncated, info = super().step(action)
        self._episode_return += reward
        return obs, reward, terminated, truncated, info

    def _checked_action(self, action):
        if action is None:
            raise ValueError("action is None: pass an array of shape "
                             f"{self.single_action_space.shape} (or (num_envs, {self.single_action_space.shape[0]})).")
        action = common.to_tensor(action, device=self.device).float()
        n = self.single_action_space.shape[0]
        if action.shape not in ((n,), (self.num_envs, n)):
            raise ValueError(f"action has shape {tuple(action.shape)}; expected ({n},) or ({self.num_envs}, {n}) "
                             f"for control mode {self.control_mode!r}")
        if not torch.isfinite(action).all():
            raise ValueError(f"action contains NaN or inf: {action.cpu().numpy()}; the policy or its input is broken")
        return action.clamp(-1.0, 1.0)

    # ------------------------------------------------------------------ observations
    def _get_obs_extra(self, info: dict) -> dict:
        # Buffers updated in place at reset are cloned, so a returned observation never changes later.
        extra = dict(
            template=self.template.clone(),
            goal_image=self.goal_image.clone(),
            true_error=self._true_error,
            target_pixel=self._target_pixel,
            target_pose=self.target.pose.raw_pose,
            camera_pose=self.camera_pose().raw_pose,
            goal_camera_pose=self.goal_camera_pose.clone(),
            target_seg_id=self.target.per_scene_id.to(self.device).int(),
            light_params=self.light_params.clone(),
            object_kinds=self.object_kinds.clone(),
            object_colours=self.object_colours.clone(),
        )
        extra.update(self.camera_model.extra())
        if self.variant_config.start_height_range is not None:
            extra.update(height_error=self._height_error.clone(), start_height=self.start_height.clone())
        extra.update(self.scene_builder.extra())
        return extra

    def get_sensor_params(self) -> dict:
        """ManiSkill's camera parameters, copied (ManiSkill returns its cached intrinsics tensor itself)."""
        return {uid: {k: v.clone() for k, v in params.items()} for uid, params in super().get_sensor_params().items()}

    @property
    def template(self) -> torch.Tensor:
        """(num_envs, 32, 32, 3) uint8 crop of the goal image around its centre."""
        x, y, w, h = TEMPLATE_BOX
        return self.goal_image[:, y:y + h, x:x + w]
