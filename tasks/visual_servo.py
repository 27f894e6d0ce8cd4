"""UR5eVisualServo-v1: eye-in-hand visual servoing to a single template (paper section 4).

**Scene.** A table (top at z = 0 in the robot base frame), one target and ``num_distractors``
distractors. Each object is a box, sphere, upright cylinder or lying capsule with random size
(1.6-4 cm, so that the target fits its 32x32 px template at the working height) and random
saturated colour; with probability ``SAME_COLOUR_PROB`` a distractor copies
the target's colour. Objects are kinematic (they never move by themselves). With
``reconfiguration_freq=1`` (the default) kinds, sizes and colours are re-drawn every episode.

**Episode.**
1. Template phase: the robot is at ``HOME_QPOS`` (camera 0.30 m above the table, looking
   straight down). The whole layout is translated so that the target lies exactly under the
   optical centre - the view the camera would have at the goal pose above the target - and
   rendered under nominal lighting. ``goal_image`` is that picture and ``template`` its
   32x32 crop around the image centre. The goal camera pose is the home pose translated
   horizontally to above the target.
2. Servo phase: the layout goes back to its sampled place (target and distractors within
   +-``SPAWN_HALF_RANGE`` of the point under the home camera, so all start in view), and the
   light direction, brightness and diffuse coefficient are randomised.

**Action.** Camera-frame velocity (v_x, v_y) in [-1, 1]^2 (optionally v_z: ``control_mode=
"pd_tool_vel_z"``), scaled to ``UR5eWristCam.MAX_SPEED`` m/s. Out-of-range values are clipped;
NaN/inf or a wrongly shaped action raises ``ValueError``.

**Errors and reward.** Pixel coordinates are continuous, origin at the top-left corner of the
image, so pixel (i, j) covers [j, j+1) x [i, i+1). The true error is the projected target centre
minus the desired point (the image centre, where the target sits in the goal image), divided by
the half image size (128 px). Reward (Eq. 4 with its sign fixed): -1 while ||e|| >= E_THRESH
(0.1), else 0. Early termination (``fail``): target centre out of view for OUT_OF_VIEW_STEPS
consecutive steps, or the camera leaves the workspace box; the final reward then makes the
episode's return exactly FAIL_RETURN (-200). Horizon 200 steps (10 Hz control).

**Success.** The true error has stayed below E_THRESH for the last SUCCESS_HOLD_STEPS (10) steps;
the episode then terminates (so "the last 10 steps of the episode" are the held ones).

**Variant ``realistic``** (``variant="realistic"``; everything above holds unless stated here).
- Table top textured with a photograph (scikit-image's brick, gravel, grass, coffee wood) or a
  procedural pattern (noise, stripes), tinted, repeated (mirrored) every 0.45-0.7 m from a random offset.
- Objects are box, sphere, cylinder, capsule or ``card`` (a flat 2.2-3.6 cm card lying on the
  table), each textured with a crop of a real photograph or a noise/stripes/checkers pattern
  (``tasks/textures.py``) under a mild random tint (grey photographs: a saturated paint); each distractor takes, with probability
  SAME_FAMILY_PROB, another texture of the target's family (same photograph or pattern kind).
- ``num_clutter`` flat strips (clutter) appear in the servo phase only (the template shows the
  target unoccluded): with probability OCCLUDER_PROB the first one lies across the target,
  covering OCCLUDER_COVER_RANGE of its footprint's diameter (``extra/occluder_cover``); the others
  lie on free table space.
- The servo phase starts with the camera straight above its home point at a height drawn from
  START_HEIGHT_RANGE (0.22-0.42 m), so the target appears 0.7-1.4x the template's size; the goal
  (and the template) stay at HOME_CAMERA_HEIGHT (0.30 m). Action: (v_x, v_y, v_z)
  (``pd_tool_vel_z``). Objects spawn within +-REALISTIC_SPAWN_HALF_RANGE so the target starts in
  view at the lowest start.
- Reward and success also require the camera height within HEIGHT_TOL (1 cm) of the goal height:
  ``within_threshold`` = ||e|| < E_THRESH and |camera z - goal z| < HEIGHT_TOL, and success = that
  held for SUCCESS_HOLD_STEPS steps. ``info["height_error"]`` is camera z - goal z (m, every variant).

**Variant ``uncalibrated``** (``variant="uncalibrated"``; ``"hard"``: the same on the realistic scenes,
3-axis action). The action is a velocity of the *nominal* camera frame ``camera_optical``, which is
the tool flange's frame translated along the tool axis (same axes), i.e. a flange-frame velocity;
the controller is unchanged. The camera really mounted there differs from that frame per episode:
- rotated about its optical axis by psi ~ U(MOUNT_PSI_RANGE) (default +-180 deg): the true image
  x axis points along (cos psi, sin psi, 0) of the nominal frame;
- tilted by tau ~ U(0, MOUNT_TILT_MAX) (3 deg) about the axis (cos phi, sin phi, 0), phi ~ U(-180, 180) deg;
  true optical frame = nominal frame @ R_tilt @ R_z(psi) (no translation);
- with focal length k * f_nominal, k ~ U(FOCAL_FACTOR_RANGE) (0.8-1.25; the field of view shrinks
  for k > 1), principal point at the image centre.
None of these is in the policy's state; ``extra["camera_mount"]`` and ``env.camera_mount`` hold
(psi deg, tau deg, phi deg, k) per env for evaluation. The true error, the out-of-view rule, the
reward and success use the true camera. The template phase puts the target on the true optical
axis (so it sits at the image centre of the goal image, and the goal camera pose is where the
flange has to go). The target spawns within +-UNCALIBRATED_TARGET_HALF_RANGE (default scenes) or
+-HARD_TARGET_HALF_RANGE (realistic scenes) so it starts in view for every mount; distractors use
the variant's usual range. The mount is drawn at reconfiguration (ManiSkill's cameras take their
pose and field of view there), from its own random stream of the episode seed: on the CPU backend
(``reconfiguration_freq=1``) every episode gets its own mount; on the GPU backend every parallel
scene keeps the mount drawn at load time, as its objects.
"""

from typing import Any, Literal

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
from mani_skill.utils.structs import Actor, Pose
from mani_skill.utils.structs.types import SimConfig

from tasks import realistic_scene as rs
from tasks.textures import render_texture, texture_bank
from tasks.ur5e import (CAMERA_OPTICAL_LINK, HOME_QPOS, OPTICAL_TO_CAMERA_LINK, WRIST_CAMERA_FOV, WRIST_CAMERA_SIZE,
                        WRIST_CAMERA_UID, UR5eWristCam, camera_height_qpos)

VARIANTS = ("default", "realistic", "uncalibrated", "hard")
"""Task conditions selectable with ``gym.make(ENV_ID, variant=...)`` (design.md "Task variants")."""
Variant = Literal[VARIANTS]
"""A variant name, as a type (command lines list the choices)."""
OBJECT_KINDS = ("box", "sphere", "cylinder", "capsule")
TEMPLATE_SIZE = 32
TEMPLATE_BOX = (WRIST_CAMERA_SIZE // 2 - TEMPLATE_SIZE // 2,) * 2 + (TEMPLATE_SIZE,) * 2
"""(x, y, w, h) px of the template in the goal image: its centre crop."""
CONTROL_FREQ = 10
"""Control steps per second (Hz); the physics runs at 100 Hz."""

CONTROL_MODES = {"default": "pd_tool_vel", "realistic": "pd_tool_vel_z", "uncalibrated": "pd_tool_vel",
                 "hard": "pd_tool_vel_z"}
"""The action space of each variant: (v_x, v_y), or (v_x, v_y, v_z) where the start height varies."""


def variant_action_dim(variant: str, control_mode: str | None = None) -> int:
    """Action size of ``variant`` under ``control_mode`` (None: the variant's own): 3 with v_z, else 2."""
    return 3 if (control_mode or CONTROL_MODES[variant]) == "pd_tool_vel_z" else 2


REALISTIC_SCENE_VARIANTS = ("realistic", "hard")
"""Variants on the textured scenes with a drawn start height."""
UNCALIBRATED_VARIANTS = ("uncalibrated", "hard")
"""Variants whose camera mount and focal length are drawn per episode."""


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


def random_colours(rng: np.random.RandomState, n: int) -> np.ndarray:
    """n saturated RGB colours in [0, 1] (HSV with saturation and value >= 0.5)."""
    hue = rng.uniform(0, 1, n)
    sat = rng.uniform(0.5, 1.0, n)
    val = rng.uniform(0.5, 1.0, n)
    k = (np.arange(6)[None] == np.floor(hue * 6)[:, None] % 6)
    f = hue * 6 - np.floor(hue * 6)
    p, q, t = val * (1 - sat), val * (1 - f * sat), val * (1 - (1 - f) * sat)
    table = np.stack([np.stack(c, -1) for c in
                      [(val, t, p), (q, val, p), (p, val, t), (p, q, val), (t, p, val), (val, p, q)]], 1)
    return table[k]


@register_env("UR5eVisualServo-v1", max_episode_steps=200)
class UR5eVisualServoEnv(BaseEnv):
    SUPPORTED_ROBOTS = ["ur5e_wrist_cam"]
    SUPPORTED_REWARD_MODES = ["dense", "none"]
    agent: UR5eWristCam

    E_THRESH = 0.1
    """Success/reward threshold on ||e|| (normalised by the half image size)."""
    OUT_OF_VIEW_STEPS = 10
    SUCCESS_HOLD_STEPS = 10
    FAIL_RETURN = -200.0
    HORIZON = 200
    SPAWN_HALF_RANGE = 0.11
    """Objects are spawned within +-this (m) of the table point under the home camera."""
    MIN_SEPARATION = 0.06
    """Minimum centre distance (m) between any two objects."""
    WORKSPACE_LOW = (0.15, -0.35, 0.12)
    WORKSPACE_HIGH = (0.75, 0.35, 0.55)
    """Box (m, base frame) the camera must stay in."""
    TABLE_COLOUR = (0.78, 0.76, 0.72)
    TABLE_CENTRE = (0.45, 0.0, 0.0)
    """Centre (m) of the realistic scenes' table top (default scenes: the same table, as a box below z = 0)."""
    NOMINAL_LIGHT = dict(azimuth=0.8, elevation=np.deg2rad(70.0), brightness=1.0, diffuse=0.7)
    ELEVATION_RANGE = (np.deg2rad(35.0), np.deg2rad(90.0))
    BRIGHTNESS_RANGE = (0.5, 1.5)
    DIFFUSE_RANGE = (0.3, 1.0)
    AMBIENT = 0.35
    DIRECTIONAL = 0.9
    # ---- variant "realistic"
    START_HEIGHT_RANGE = (0.22, 0.42)
    """Camera height (m above the table) at the start of the servo phase."""
    HEIGHT_TOL = 0.01
    """|camera z - goal z| (m) below which the height counts as reached (realistic variant)."""
    REALISTIC_SPAWN_HALF_RANGE = 0.10
    SAME_FAMILY_PROB = 0.5
    NUM_CLUTTER = 3
    OCCLUDER_PROB = 0.5
    OCCLUDER_COVER_RANGE = (0.15, 0.4)
    """Fraction of the target footprint's diameter that an occluding strip covers."""
    TABLE_TILE_RANGE = (0.45, 0.7)
    """Period (m) of the table texture."""
    # ---- variants "uncalibrated" and "hard" (defaults of the constructor's mount arguments)
    MOUNT_PSI_RANGE = (-180.0, 180.0)
    """Camera rotation about its optical axis relative to the flange (deg)."""
    MOUNT_TILT_MAX = 3.0
    """Largest tilt of the optical axis off the tool axis (deg)."""
    FOCAL_FACTOR_RANGE = (0.8, 1.25)
    """True focal length over the nominal one."""
    UNCALIBRATED_TARGET_HALF_RANGE = 0.075
    """Target spawn half range (m), default scenes: in view at depth 0.284 m for k <= 1.25, any psi
    and a 3 deg tilt (inscribed radius of the view 0.131 - 0.015 m >= 0.075 * sqrt(2) + 0.01 m)."""
    HARD_TARGET_HALF_RANGE = 0.05
    """The same on the realistic scenes from the lowest start (depth 0.19 m: 0.088 - 0.010 m)."""

    def __init__(self, *args, robot_uids="ur5e_wrist_cam", variant: str = "default", num_distractors: int = 4,
                 same_colour_prob: float = 0.0, num_clutter: int | None = None, reconfiguration_freq=None,
                 num_envs: int = 1, obs_mode: str = "rgb", control_mode: str | None = None,
                 mount_psi_range: tuple[float, float] | None = None, mount_tilt_max: float | None = None,
                 focal_factor_range: tuple[float, float] | None = None, **kwargs):
        """``mount_psi_range`` (deg), ``mount_tilt_max`` (deg), ``focal_factor_range``: the camera-mount
        draws of the uncalibrated variants (None: MOUNT_PSI_RANGE, MOUNT_TILT_MAX, FOCAL_FACTOR_RANGE);
        a degenerate range fixes the value (tests)."""
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; choose from {VARIANTS}")
        if control_mode is None:
            control_mode = CONTROL_MODES[variant]
        if variant in REALISTIC_SCENE_VARIANTS and control_mode != "pd_tool_vel_z":
            raise ValueError(f"variant {variant!r} draws the start height, so it needs the 3-axis action "
                             f"control_mode='pd_tool_vel_z' (got {control_mode!r})")
        self.realistic_scene = variant in REALISTIC_SCENE_VARIANTS
        self.uncalibrated = variant in UNCALIBRATED_VARIANTS
        mount = dict(mount_psi_range=mount_psi_range, mount_tilt_max=mount_tilt_max,
                     focal_factor_range=focal_factor_range)
        if not self.uncalibrated and any(v is not None for v in mount.values()):
            raise ValueError(f"{', '.join(k for k, v in mount.items() if v is not None)} only apply to the variants "
                             f"{UNCALIBRATED_VARIANTS} (got variant={variant!r})")
        self.mount_psi_range = tuple(mount_psi_range if mount_psi_range is not None else self.MOUNT_PSI_RANGE)
        self.mount_tilt_max = float(mount_tilt_max if mount_tilt_max is not None else self.MOUNT_TILT_MAX)
        self.focal_factor_range = tuple(focal_factor_range if focal_factor_range is not None
                                        else self.FOCAL_FACTOR_RANGE)
        if not (self.mount_psi_range[0] <= self.mount_psi_range[1] and 0 <= self.mount_tilt_max
                and 0 < self.focal_factor_range[0] <= self.focal_factor_range[1]):
            raise ValueError(f"bad camera-mount ranges: psi {self.mount_psi_range} deg (low <= high), tilt max "
                             f"{self.mount_tilt_max} deg (>= 0), focal factor {self.focal_factor_range} "
                             "(0 < low <= high)")
        if num_distractors < 0:
            raise ValueError(f"num_distractors must be >= 0, got {num_distractors}")
        if not 0.0 <= same_colour_prob <= 1.0:
            raise ValueError(f"same_colour_prob must be in [0, 1], got {same_colour_prob}")
        if num_clutter is None:
            num_clutter = self.NUM_CLUTTER if self.realistic_scene else 0
        if num_clutter < 0 or (not self.realistic_scene and num_clutter > 0):
            raise ValueError(f"num_clutter must be >= 0 and is only available with the variants "
                             f"{REALISTIC_SCENE_VARIANTS} (got {num_clutter} with variant={variant!r})")
        self.variant = variant
        self.num_distractors = num_distractors
        self.same_colour_prob = same_colour_prob
        self.num_clutter = num_clutter
        self._spawn_half_range = self.REALISTIC_SPAWN_HALF_RANGE if self.realistic_scene else self.SPAWN_HALF_RANGE
        self._target_half_range = self._spawn_half_range
        if self.uncalibrated:
            self._target_half_range = (self.HARD_TARGET_HALF_RANGE if self.realistic_scene
                                       else self.UNCALIBRATED_TARGET_HALF_RANGE)
        if reconfiguration_freq is None:
            reconfiguration_freq = 1 if num_envs == 1 else 0
        self._intrinsics_np = camera_intrinsics()
        super().__init__(*args, robot_uids=robot_uids, reconfiguration_freq=reconfiguration_freq,
                         num_envs=num_envs, obs_mode=obs_mode, control_mode=control_mode, **kwargs)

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
    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose())

    def _load_scene(self, options: dict):
        # ManiSkill re-seeds the episode RNG after reconfiguration, so _initialize_episode would replay
        # the same numbers: draw the objects from a separate stream of the same episode seed.
        rng = BatchedRNG.from_rngs([np.random.RandomState([int(seed), 1]) for seed in self._episode_seed])
        if self.realistic_scene:
            self._load_realistic_scene(rng)
        else:
            self._load_default_scene(rng)
        self._allocate_buffers()
        if self.uncalibrated:
            self._draw_camera_mount()

    def _draw_camera_mount(self):
        """Draw each env's camera mount (psi, tilt, tilt azimuth, focal factor) from its own stream of the
        episode seed, and hand the wrist camera's pose on ``camera_link`` and its field of view to the agent,
        whose sensor config ManiSkill reads after ``_load_scene``."""
        draws = []
        for seed in self._episode_seed:
            r = np.random.RandomState([int(seed), 2])
            draws.append([r.uniform(*self.mount_psi_range), r.uniform(0.0, self.mount_tilt_max),
                          r.uniform(-180.0, 180.0), r.uniform(*self.focal_factor_range)])
        draws = np.asarray(draws, dtype=np.float64)
        rotations = np.stack([mount_rotation(*np.deg2rad(d[:3])) for d in draws])  # true optical in nominal optical
        sapien_axes = OPTICAL_TO_CAMERA_LINK  # camera_link (SAPIEN camera axes) in camera_optical
        local = np.einsum("ji,njk,kl->nil", sapien_axes, rotations, sapien_axes)  # camera in camera_link
        focal = draws[:, 3] * camera_intrinsics()[0, 0]
        self.camera_mount = common.to_tensor(draws, device=self.device).float()
        self._mount_pose = Pose.create_from_pq(
            torch.zeros(self.num_envs, 3), matrix_to_quaternion(torch.as_tensor(rotations)).float(), device=self.device)
        intrinsics = np.tile(camera_intrinsics(), (self.num_envs, 1, 1))
        intrinsics[:, 0, 0] = intrinsics[:, 1, 1] = focal
        self._true_intrinsics = common.to_tensor(intrinsics, device=self.device).float()
        self.agent.wrist_camera_mount = (
            Pose.create_from_pq(torch.zeros(self.num_envs, 3), matrix_to_quaternion(torch.as_tensor(local)).float()),
            [float(2 * np.arctan(WRIST_CAMERA_SIZE / 2 / f)) for f in focal])

    def _allocate_buffers(self):
        """Per-env state that _initialize_episode fills for the envs it resets (a reconfiguration
        always resets every env, so allocating here loses nothing)."""
        n, device = self.num_envs, self.device
        self.goal_image = torch.zeros(n, WRIST_CAMERA_SIZE, WRIST_CAMERA_SIZE, 3, dtype=torch.uint8, device=device)
        self.goal_camera_pose = torch.zeros(n, 7, device=device)
        self.light_params = torch.zeros(n, 4, device=device)
        self.start_height = torch.zeros(n, device=device)
        self.occluder_cover = torch.zeros(n, device=device)
        self._episode_return = torch.zeros(n, device=device)
        self._out_of_view_count = torch.zeros(n, dtype=torch.int32, device=device)
        self._in_thresh_streak = torch.zeros(n, dtype=torch.int32, device=device)

    def _load_default_scene(self, rng: BatchedRNG):
        table = self.scene.create_actor_builder()
        table.add_box_visual(half_size=[0.6, 0.6, 0.02], material=sapien.render.RenderMaterial(
            base_color=[*self.TABLE_COLOUR, 1.0], roughness=0.9))
        table.initial_pose = sapien.Pose(p=[0.45, 0.0, -0.02])
        self.table = table.build_static(name="table")

        n_obj = 1 + self.num_distractors
        kinds = rng.randint(0, len(OBJECT_KINDS), size=n_obj)  # (num_envs, n_obj)
        sizes = rng.uniform(0.0, 1.0, size=(n_obj, 3))  # fractions, mapped to metres per kind below
        colours = np.stack([random_colours(r, n_obj) for r in rng.rngs])
        same = rng.uniform(0, 1, size=n_obj) < self.same_colour_prob
        same[:, 0] = False
        colours[same] = np.repeat(colours[:, :1], n_obj, 1)[same]
        rest_z = np.zeros((self.num_envs, n_obj))
        self.objects: list[Actor] = []
        for j in range(n_obj):
            per_env = []
            for i in range(self.num_envs):
                builder = self.scene.create_actor_builder()
                rest_z[i, j] = self._add_primitive(builder, OBJECT_KINDS[kinds[i, j]], sizes[i, j], colours[i, j])
                builder.set_scene_idxs([i])
                builder.initial_pose = sapien.Pose(p=[0.45, 0.0, 0.5 + 0.1 * j])
                per_env.append(builder.build_kinematic(name=f"object_{j}_env_{i}"))
            self.objects.append(Actor.merge(per_env, name="target" if j == 0 else f"distractor_{j - 1}"))
        self.target = self.objects[0]
        self.clutter: list[Actor] = []
        self.object_kinds = common.to_tensor(kinds, device=self.device).long()
        self.object_colours = common.to_tensor(colours, device=self.device).float()
        self._object_rest_z = common.to_tensor(rest_z, device=self.device).float()

    def _load_realistic_scene(self, rng: BatchedRNG):
        """Textured table, textured objects (target first) and clutter strips (see the module docstring)."""
        bank = texture_bank()
        n_obj, n_tex = 1 + self.num_distractors, len(bank.object_images)
        tables = []
        for i, r in enumerate(rng.rngs):  # mirrored repeats: the table texture has no seams
            texture = render_texture(bank.table_images[r.randint(len(bank.table_images))], 1 - r.uniform(0, 0.45, 3),
                                     address_mode="mirror", mipmap_levels=7)
            shape = rs.table_top_mesh(0.6, r.uniform(*self.TABLE_TILE_RANGE), r.uniform(0, 1, 2),
                                      rs.textured_material(texture))
            builder = self.scene.create_actor_builder()
            builder.set_scene_idxs([i])
            builder.initial_pose = sapien.Pose(p=self.TABLE_CENTRE)
            tables.append(builder.build_kinematic(name=f"table_env_{i}"))
            rs.attach_shape(tables[-1], shape)
        self.table = Actor.merge(tables, name="table")

        kinds = rng.randint(0, len(rs.REALISTIC_KINDS), size=n_obj)
        sizes = rng.uniform(0.0, 1.0, size=(n_obj, 3))
        textures = rng.randint(0, n_tex, size=n_obj)
        same_family = rng.uniform(0, 1, size=n_obj) < self.SAME_FAMILY_PROB
        for i, r in enumerate(rng.rngs):  # distractors of the target's texture family
            members = np.setdiff1d(bank.family_members(bank.object_families[textures[i, 0]]), textures[i, :1])
            for j in np.flatnonzero(same_family[i, 1:]) + 1:
                textures[i, j] = members[r.randint(len(members))]
        tints = self._texture_tints(rng, textures)
        rest_z = np.zeros((self.num_envs, n_obj))
        footprint = np.zeros((self.num_envs, n_obj))
        self.objects = []
        for j in range(n_obj):
            per_env = []
            for i in range(self.num_envs):
                kind = rs.REALISTIC_KINDS[kinds[i, j]]
                dims = rs.object_dimensions(kind, sizes[i, j])
                rest_z[i, j], footprint[i, j] = rs.rest_height(kind, dims), rs.footprint_radius(kind, dims)
                per_env.append(self._build_textured(kind, dims, bank.object_images[textures[i, j]], tints[i, j], i,
                                                    f"object_{j}_env_{i}", z=0.5 + 0.1 * j))
            self.objects.append(Actor.merge(per_env, name="target" if j == 0 else f"distractor_{j - 1}"))
        self.target = self.objects[0]

        clutter_sizes = rng.uniform(0.0, 1.0, size=(self.num_clutter, 2))
        clutter_textures = rng.randint(0, n_tex, size=self.num_clutter)
        clutter_tints = self._texture_tints(rng, clutter_textures)
        clutter_half = np.stack([0.018 + 0.012 * clutter_sizes[..., 0], 0.006 + 0.006 * clutter_sizes[..., 1]], -1)
        self.clutter = []
        for k in range(self.num_clutter):
            per_env = [self._build_textured("card", dict(half_size=[*clutter_half[i, k], rs.CARD_HALF_THICKNESS]),
                                            bank.object_images[clutter_textures[i, k]], clutter_tints[i, k], i,
                                            f"clutter_{k}_env_{i}", z=-1.0 - 0.1 * k)
                       for i in range(self.num_envs)]
            self.clutter.append(Actor.merge(per_env, name=f"clutter_{k}"))
        self.object_kinds = common.to_tensor(kinds, device=self.device).long()
        self.object_colours = common.to_tensor(tints, device=self.device).float()
        self.object_textures = common.to_tensor(textures, device=self.device).long()
        self._object_rest_z = common.to_tensor(rest_z, device=self.device).float()
        self._object_footprint = footprint
        self._clutter_half = clutter_half

    @staticmethod
    def _texture_tints(rng: BatchedRNG, textures: np.ndarray) -> np.ndarray:
        """(num_envs, n, 3) base colours for object textures ``textures`` (num_envs, n): a mild tint
        (each channel in [0.7, 1]) for colour images, a saturated paint for grey photographs."""
        mild = 1 - rng.uniform(0, 0.3, size=(textures.shape[1], 3))
        paint = np.stack([random_colours(r, textures.shape[1]) for r in rng.rngs])
        grey = np.asarray(texture_bank().object_grey)[textures]
        return np.where(grey[..., None], paint, mild)

    def _build_textured(self, kind: str, dims: dict, image: np.ndarray, tint, env: int, name: str, z: float) -> Actor:
        """One kinematic object of ``kind`` in sub-scene ``env`` (parked at height z) showing ``image``
        (HxWx3 uint8) tinted by ``tint``."""
        builder = self.scene.create_actor_builder()
        material = rs.textured_material(render_texture(image, tint))
        mesh = rs.add_object_visual(builder, kind, dims, material)
        builder.set_scene_idxs([env])
        builder.initial_pose = sapien.Pose(p=[0.45, 0.0, z])
        actor = builder.build_kinematic(name=name)
        if mesh is not None:
            rs.attach_shape(actor, mesh)
        return actor

    @staticmethod
    def _add_primitive(builder, kind: str, u: np.ndarray, colour: np.ndarray) -> float:
        """Add one visual primitive sized by fractions ``u`` in [0, 1]^3; returns its rest height (m)."""
        material = sapien.render.RenderMaterial(base_color=[*colour, 1.0], roughness=0.6)
        lerp = lambda a, b, t: a + (b - a) * t
        if kind == "box":
            half = [lerp(0.008, 0.014, u[0]), lerp(0.008, 0.014, u[1]), lerp(0.008, 0.016, u[2])]
            builder.add_box_visual(half_size=half, material=material)
            return half[2]
        if kind == "sphere":
            radius = lerp(0.009, 0.014, u[0])
            builder.add_sphere_visual(radius=radius, material=material)
            return radius
        if kind == "cylinder":  # SAPIEN cylinders lie along x: stand it up
            radius, half_length = lerp(0.008, 0.013, u[0]), lerp(0.008, 0.016, u[1])
            builder.add_cylinder_visual(radius=radius, half_length=half_length, material=material,
                                        pose=sapien.Pose(q=[np.sqrt(0.5), 0, np.sqrt(0.5), 0]))
            return half_length
        radius, half_length = lerp(0.006, 0.009, u[0]), lerp(0.006, 0.011, u[1])
        builder.add_capsule_visual(radius=radius, half_length=half_length, material=material)
        return radius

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
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        n_obj = len(self.objects)
        self._set_robot(np.tile(HOME_QPOS, (b, 1)))
        home_xy = self._home_ground_xy()

        xy = np.stack([self._sample_layout(r, n_obj) for r in rng.rngs]) + home_xy  # (b, n_obj, 2)
        yaw = rng.uniform(-np.pi, np.pi, size=n_obj)
        xy_t = common.to_tensor(xy, device=self.device).float()
        quat = common.to_tensor(np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1),
                                device=self.device).float()

        # Template phase: the layout translated so that the target is under the optical centre (on the
        # true optical axis when the mount is uncalibrated).
        aim_xy = self._optical_axis_xy(env_idx)[:, None] if self.uncalibrated else torch.as_tensor(
            home_xy, device=self.device).float()
        shift = aim_xy - xy_t[:, :1]
        self._place_objects(env_idx, xy_t + shift, quat)
        self._hide_clutter(env_idx)
        self._place_table(env_idx, shift[:, 0])
        nominal = self.NOMINAL_LIGHT
        self._set_lighting(env_idx, np.tile([nominal["azimuth"], nominal["elevation"], nominal["brightness"],
                                             nominal["diffuse"]], (b, 1)))
        self.goal_image[env_idx] = self._render_wrist_rgb()[env_idx]
        home_pose = self._camera_pose()
        goal_pose = home_pose.raw_pose[env_idx].clone()
        goal_pose[:, :2] -= shift[:, 0]
        self.goal_camera_pose[env_idx] = goal_pose

        # Servo phase: objects at their sampled places, randomised lighting.
        self._place_objects(env_idx, xy_t, quat)
        self._place_table(env_idx, torch.zeros_like(shift[:, 0]))
        params = np.stack([rng.uniform(0, 2 * np.pi), rng.uniform(*self.ELEVATION_RANGE),
                           rng.uniform(*self.BRIGHTNESS_RANGE), rng.uniform(*self.DIFFUSE_RANGE)], -1)
        self._set_lighting(env_idx, params)
        self.light_params[env_idx] = common.to_tensor(params, device=self.device).float()
        if self.realistic_scene:
            heights = rng.uniform(*self.START_HEIGHT_RANGE)
            self._set_robot(np.stack([camera_height_qpos(h) for h in heights]))
            self.start_height[env_idx] = common.to_tensor(heights, device=self.device).float()
            self._place_clutter(env_idx, rng, xy)
        self._episode_return[env_idx] = 0
        self._out_of_view_count[env_idx] = 0
        self._in_thresh_streak[env_idx] = 0
        if self.gpu_sim_enabled:
            self._gpu_sync()
        self._update_truth()

    def _sample_layout(self, rng: np.random.RandomState, n_obj: int) -> np.ndarray:
        """(n_obj, 2) xy offsets (m) from the home ground point, pairwise >= MIN_SEPARATION apart; the
        target (first) within +-_target_half_range, the others within +-_spawn_half_range."""
        placed = []
        while len(placed) < n_obj:
            half = self._target_half_range if not placed else self._spawn_half_range
            candidate = rng.uniform(-half, half, 2)
            if all(np.linalg.norm(candidate - p) >= self.MIN_SEPARATION for p in placed):
                placed.append(candidate)
        return np.stack(placed)

    def _place_objects(self, env_idx: torch.Tensor, xy: torch.Tensor, quat: torch.Tensor):
        for j, obj in enumerate(self.objects):
            p = torch.cat([xy[:, j], self._object_rest_z[env_idx, j:j + 1]], -1)
            obj.set_pose(Pose.create_from_pq(p, quat[:, j]))
        if self.gpu_sim_enabled:
            self._gpu_sync()

    def _set_robot(self, qpos: np.ndarray):
        """Put the reset envs' arms at ``qpos`` (len(env_idx), 6) at rest; the controller's virtual
        target restarts from there."""
        self.agent.robot.set_qpos(common.to_tensor(qpos, device=self.device).float())
        self.agent.robot.set_qvel(torch.zeros(len(qpos), 6, device=self.device))
        self.agent.controller.reset()
        if self.gpu_sim_enabled:
            self._gpu_sync()

    def _place_table(self, env_idx: torch.Tensor, shift: torch.Tensor):
        """Realistic scenes: translate the textured table by ``shift`` (len(env_idx), 2) m, so the
        template phase moves the whole scene rigidly (a textured table is not translation invariant);
        the default scenes' uniform table never moves."""
        if not self.realistic_scene:
            return
        p = torch.tensor(self.TABLE_CENTRE, device=self.device).repeat(len(env_idx), 1)
        p[:, :2] += shift
        self.table.set_pose(Pose.create_from_pq(p))
        if self.gpu_sim_enabled:
            self._gpu_sync()

    def _hide_clutter(self, env_idx: torch.Tensor):
        """Park the clutter under the table (out of sight), as in the template phase."""
        for k, item in enumerate(self.clutter):
            p = torch.tensor([[0.45, 0.0, -1.0 - 0.1 * k]], device=self.device).expand(len(env_idx), 3)
            item.set_pose(Pose.create_from_pq(p))
        if self.gpu_sim_enabled:
            self._gpu_sync()

    def _place_clutter(self, env_idx: torch.Tensor, rng: BatchedRNG, xy: np.ndarray):
        """Servo-phase clutter: with probability OCCLUDER_PROB strip 0 lies across the target (just above
        its top), covering a fraction in OCCLUDER_COVER_RANGE of its footprint's diameter; the others
        (and strip 0 otherwise) lie flat on free table space, each slightly higher than the previous so
        overlapping strips never z-fight. ``xy`` (b, n_obj, 2) are the objects' places (m)."""
        b, n = len(env_idx), self.num_clutter
        pose = np.zeros((b, n, 7))
        pose[..., 3] = 1.0
        cover = np.zeros(b)
        home = self._home_ground_xy()
        for row, (i, r) in enumerate(zip(env_idx.tolist(), rng.rngs)):
            footprint, top = self._object_footprint[i], 2 * self._object_rest_z[i].cpu().numpy()
            for k in range(n):
                half = self._clutter_half[i, k]
                angle = r.uniform(0, 2 * np.pi)
                if k == 0 and r.uniform() < self.OCCLUDER_PROB:
                    cover[row] = r.uniform(*self.OCCLUDER_COVER_RANGE)
                    offset = half[1] + footprint[0] * (1 - 2 * cover[row])
                    centre = xy[row, 0] + offset * np.array([np.cos(angle), np.sin(angle)])
                    z = top[0] + rs.CARD_HALF_THICKNESS + 2e-4
                    heading = angle + np.pi / 2  # the strip's long side across the offset direction
                else:
                    centre, z, heading = self._free_table_spot(r, home, xy[row], footprint, np.hypot(*half))
                    z += (1 + 2.5 * k) * rs.CARD_HALF_THICKNESS
                pose[row, k, :3] = [*centre, z]
                pose[row, k, 3:] = [np.cos(heading / 2), 0, 0, np.sin(heading / 2)]
        pose_t = common.to_tensor(pose, device=self.device).float()
        for k, item in enumerate(self.clutter):
            item.set_pose(Pose.create_from_pq(pose_t[:, k, :3], pose_t[:, k, 3:]))
        self.occluder_cover[env_idx] = common.to_tensor(cover, device=self.device).float()
        if self.gpu_sim_enabled:
            self._gpu_sync()

    def _free_table_spot(self, rng: np.random.RandomState, home: np.ndarray, xy: np.ndarray, footprint: np.ndarray,
                         radius: float, tries: int = 50):
        """(centre xy, z = 0, heading) of a strip of bounding radius ``radius`` within the spawn square
        around ``home`` (m), clear of every object footprint; after ``tries`` misses the strip is
        parked under the table."""
        for _ in range(tries):
            centre = home + rng.uniform(-self._spawn_half_range, self._spawn_half_range, 2)
            if np.all(np.linalg.norm(xy - centre, axis=-1) >= footprint + radius + 0.005):
                return centre, 0.0, rng.uniform(-np.pi, np.pi)
        return home, -1.0, 0.0

    def _gpu_sync(self):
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
        if not self.realistic_scene or self.uncalibrated:
            raise ValueError("views_above_goal needs the 'realistic' variant (a textured table that moves with the "
                             "layout, and a calibrated camera whose goal is straight above the target)")
        actors = [*self.objects, *self.clutter, self.table]
        saved = [actor.pose.raw_pose.clone() for actor in actors]
        qpos = self.agent.robot.get_qpos().clone()
        shift = torch.as_tensor(self._home_ground_xy(), device=self.device).float() - self.target.pose.p[:, :2]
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

    def _camera_pose(self) -> Pose:
        """World pose of the camera_optical frame (OpenCV convention), batched."""
        return self.agent.robot.links_map[CAMERA_OPTICAL_LINK].pose

    def _true_camera(self) -> tuple[Pose, torch.Tensor]:
        """World pose of the real camera's optical frame (OpenCV convention) and its (num_envs, 3, 3)
        or 3x3 intrinsics: ``camera_optical`` and the nominal intrinsics unless the mount is uncalibrated."""
        if not self.uncalibrated:
            return self._camera_pose(), self.intrinsics
        return self._camera_pose() * self._mount_pose, self._true_intrinsics

    def _optical_axis_xy(self, env_idx: torch.Tensor) -> torch.Tensor:
        """(len(env_idx), 2) xy (m) where the true optical axis meets the horizontal plane through the
        reset envs' target centres (at rest)."""
        camera, _ = self._true_camera()
        axis = quaternion_to_matrix(camera.q[env_idx])[:, :, 2]
        origin = camera.p[env_idx]
        depth = (self._object_rest_z[env_idx, 0] - origin[:, 2]) / axis[:, 2]
        return origin[:, :2] + depth[:, None] * axis[:, :2]

    def _home_ground_xy(self) -> np.ndarray:
        """xy (m) of the table point under the home camera's optical centre."""
        p = self._camera_pose().p[0].cpu().numpy()
        return p[:2]

    # ------------------------------------------------------------------ truth, evaluation, reward
    @property
    def intrinsics(self) -> torch.Tensor:
        return torch.as_tensor(self._intrinsics_np, device=self.device, dtype=torch.float32)

    def _update_truth(self):
        """Project the target centre; update the out-of-view and in-threshold counters."""
        camera = self._camera_pose()
        true_camera, intrinsics = self._true_camera()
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
        """The per-step goal condition: ||e|| < E_THRESH, and in the realistic variant also
        |camera z - goal z| < HEIGHT_TOL (the realistic scenes)."""
        within = torch.linalg.norm(self._true_error, dim=-1) < self.E_THRESH
        if self.realistic_scene:
            within &= self._height_error.abs() < self.HEIGHT_TOL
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
            camera_pose=self._camera_pose().raw_pose,
            goal_camera_pose=self.goal_camera_pose.clone(),
            target_seg_id=self.target.per_scene_id.to(self.device).int(),
            light_params=self.light_params.clone(),
            object_kinds=self.object_kinds.clone(),
            object_colours=self.object_colours.clone(),
        )
        if self.uncalibrated:
            extra.update(camera_mount=self.camera_mount.clone())
        if self.realistic_scene:
            extra.update(height_error=self._height_error.clone(), start_height=self.start_height.clone(),
                         occluder_cover=self.occluder_cover.clone(), object_textures=self.object_textures.clone())
        return extra

    def get_sensor_params(self) -> dict:
        """ManiSkill's camera parameters, copied (ManiSkill returns its cached intrinsics tensor itself)."""
        return {uid: {k: v.clone() for k, v in params.items()} for uid, params in super().get_sensor_params().items()}

    @property
    def template(self) -> torch.Tensor:
        """(num_envs, 32, 32, 3) uint8 crop of the goal image around its centre."""
        x, y, w, h = TEMPLATE_BOX
        return self.goal_image[:, y:y + h, x:x + w]
