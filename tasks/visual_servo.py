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
from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Actor, Pose
from mani_skill.utils.structs.types import SimConfig

from tasks.ur5e import (CAMERA_OPTICAL_LINK, HOME_QPOS, WRIST_CAMERA_FOV, WRIST_CAMERA_SIZE, WRIST_CAMERA_UID,
                        UR5eWristCam)

VARIANTS = ("default",)
"""Task conditions selectable with ``gym.make(ENV_ID, variant=...)`` (design.md "Task variants")."""
Variant = Literal[VARIANTS]
"""A variant name, as a type (command lines list the choices)."""
OBJECT_KINDS = ("box", "sphere", "cylinder", "capsule")
TEMPLATE_SIZE = 32


def wrist_rgb(obs: dict) -> torch.Tensor:
    """(N, H, W, 3) uint8 wrist-camera images of a (batched) task observation."""
    return obs["sensor_data"][WRIST_CAMERA_UID]["rgb"]


def camera_intrinsics(size: int = WRIST_CAMERA_SIZE, fov: float = WRIST_CAMERA_FOV) -> np.ndarray:
    """3x3 pinhole matrix (pixels) of the wrist camera, principal point at the image centre."""
    f = (size / 2) / np.tan(fov / 2)
    return np.array([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]])


def project_to_camera(points: torch.Tensor, camera_pose: Pose, intrinsics: torch.Tensor):
    """World points (N, 3) -> (pixels (N, 2), depth (N,) in metres along the optical axis).

    ``camera_pose`` is the world pose of the ``camera_optical`` frame (OpenCV convention)."""
    rotation = quaternion_to_matrix(camera_pose.q)  # camera -> world
    in_camera = torch.einsum("nji,nj->ni", rotation, points - camera_pose.p)
    depth = in_camera[:, 2]
    uv = torch.einsum("ij,nj->ni", intrinsics, in_camera)[:, :2] / depth.clamp(min=1e-6)[:, None]
    return uv, depth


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
    NOMINAL_LIGHT = dict(azimuth=0.8, elevation=np.deg2rad(70.0), brightness=1.0, diffuse=0.7)
    ELEVATION_RANGE = (np.deg2rad(35.0), np.deg2rad(90.0))
    BRIGHTNESS_RANGE = (0.5, 1.5)
    DIFFUSE_RANGE = (0.3, 1.0)
    AMBIENT = 0.35
    DIRECTIONAL = 0.9

    def __init__(self, *args, robot_uids="ur5e_wrist_cam", variant: str = "default", num_distractors: int = 4,
                 same_colour_prob: float = 0.0, reconfiguration_freq=None, num_envs: int = 1, obs_mode: str = "rgb",
                 control_mode: str = "pd_tool_vel", **kwargs):
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        self.variant = variant
        if num_distractors < 0:
            raise ValueError(f"num_distractors must be >= 0, got {num_distractors}")
        if not 0.0 <= same_colour_prob <= 1.0:
            raise ValueError(f"same_colour_prob must be in [0, 1], got {same_colour_prob}")
        self.num_distractors = num_distractors
        self.same_colour_prob = same_colour_prob
        if reconfiguration_freq is None:
            reconfiguration_freq = 1 if num_envs == 1 else 0
        self._intrinsics_np = camera_intrinsics()
        super().__init__(*args, robot_uids=robot_uids, reconfiguration_freq=reconfiguration_freq,
                         num_envs=num_envs, obs_mode=obs_mode, control_mode=control_mode, **kwargs)

    # ------------------------------------------------------------------ configuration
    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=100, control_freq=10)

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
        table = self.scene.create_actor_builder()
        table.add_box_visual(half_size=[0.6, 0.6, 0.02], material=sapien.render.RenderMaterial(
            base_color=[*self.TABLE_COLOUR, 1.0], roughness=0.9))
        table.initial_pose = sapien.Pose(p=[0.45, 0.0, -0.02])
        self.table = table.build_static(name="table")

        n_obj = 1 + self.num_distractors
        # ManiSkill re-seeds the episode RNG after reconfiguration, so _initialize_episode would replay
        # the same numbers: draw the objects from a separate stream of the same episode seed.
        rng = BatchedRNG.from_rngs([np.random.RandomState([int(seed), 1]) for seed in self._episode_seed])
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
        self.object_kinds = common.to_tensor(kinds, device=self.device).long()
        self.object_colours = common.to_tensor(colours, device=self.device).float()
        self._object_rest_z = common.to_tensor(rest_z, device=self.device).float()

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
        self.agent.robot.set_qpos(common.to_tensor(np.tile(HOME_QPOS, (b, 1)), device=self.device).float())
        self.agent.robot.set_qvel(torch.zeros(b, 6, device=self.device))
        self.agent.controller.reset()
        if self.gpu_sim_enabled:
            self._gpu_sync()
        home_xy = self._home_ground_xy()

        xy = np.stack([self._sample_layout(r, n_obj) for r in rng.rngs]) + home_xy  # (b, n_obj, 2)
        yaw = rng.uniform(-np.pi, np.pi, size=n_obj)
        xy_t = common.to_tensor(xy, device=self.device).float()
        quat = common.to_tensor(np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1),
                                device=self.device).float()

        # Template phase: the layout translated so that the target is under the optical centre.
        shift = torch.as_tensor(home_xy, device=self.device).float() - xy_t[:, :1]
        self._place_objects(env_idx, xy_t + shift, quat)
        nominal = self.NOMINAL_LIGHT
        self._set_lighting(env_idx, np.tile([nominal["azimuth"], nominal["elevation"], nominal["brightness"],
                                             nominal["diffuse"]], (b, 1)))
        goal_rgb = self._render_wrist_rgb()[env_idx]
        if not hasattr(self, "goal_image") or self.goal_image.shape[0] != self.num_envs:
            self.goal_image = torch.zeros(self.num_envs, WRIST_CAMERA_SIZE, WRIST_CAMERA_SIZE, 3, dtype=torch.uint8,
                                          device=self.device)
            self.goal_camera_pose = torch.zeros(self.num_envs, 7, device=self.device)
            self.light_params = torch.zeros(self.num_envs, 4, device=self.device)
            self._episode_return = torch.zeros(self.num_envs, device=self.device)
            self._out_of_view_count = torch.zeros(self.num_envs, dtype=torch.int32, device=self.device)
            self._in_thresh_streak = torch.zeros(self.num_envs, dtype=torch.int32, device=self.device)
        self.goal_image[env_idx] = goal_rgb
        home_pose = self._camera_pose()
        goal_pose = home_pose.raw_pose[env_idx].clone()
        goal_pose[:, :2] -= shift[:, 0]
        self.goal_camera_pose[env_idx] = goal_pose

        # Servo phase: objects at their sampled places, randomised lighting.
        self._place_objects(env_idx, xy_t, quat)
        params = np.stack([rng.uniform(0, 2 * np.pi), rng.uniform(*self.ELEVATION_RANGE),
                           rng.uniform(*self.BRIGHTNESS_RANGE), rng.uniform(*self.DIFFUSE_RANGE)], -1)
        self._set_lighting(env_idx, params)
        self.light_params[env_idx] = common.to_tensor(params, device=self.device).float()
        self._episode_return[env_idx] = 0
        self._out_of_view_count[env_idx] = 0
        self._in_thresh_streak[env_idx] = 0
        if self.gpu_sim_enabled:
            self._gpu_sync()
        self._update_truth()

    def _sample_layout(self, rng: np.random.RandomState, n_obj: int) -> np.ndarray:
        """(n_obj, 2) xy offsets (m) from the home ground point, pairwise >= MIN_SEPARATION apart."""
        placed = []
        while len(placed) < n_obj:
            candidate = rng.uniform(-self.SPAWN_HALF_RANGE, self.SPAWN_HALF_RANGE, 2)
            if all(np.linalg.norm(candidate - p) >= self.MIN_SEPARATION for p in placed):
                placed.append(candidate)
        return np.stack(placed)

    def _place_objects(self, env_idx: torch.Tensor, xy: torch.Tensor, quat: torch.Tensor):
        for j, obj in enumerate(self.objects):
            p = torch.cat([xy[:, j], self._object_rest_z[env_idx, j:j + 1]], -1)
            obj.set_pose(Pose.create_from_pq(p, quat[:, j]))
        if self.gpu_sim_enabled:
            self._gpu_sync()

    def _gpu_sync(self):
        self.scene._gpu_apply_all()
        self.scene.px.gpu_update_articulation_kinematics()
        self.scene._gpu_fetch_all()

    def _render_wrist_rgb(self) -> torch.Tensor:
        """(num_envs, H, W, 3) uint8 wrist image of the current state (all envs are rendered)."""
        return self._get_obs_sensor_data()[WRIST_CAMERA_UID]["rgb"]

    def _camera_pose(self) -> Pose:
        """World pose of the camera_optical frame (OpenCV convention), batched."""
        return self.agent.robot.links_map[CAMERA_OPTICAL_LINK].pose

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
        uv, depth = project_to_camera(self.target.pose.p, camera, self.intrinsics)
        self._target_pixel = uv
        self._true_error = (uv - WRIST_CAMERA_SIZE / 2) / (WRIST_CAMERA_SIZE / 2)
        in_view = (depth > 0) & (uv >= 0).all(-1) & (uv < WRIST_CAMERA_SIZE).all(-1)
        self._target_in_view = in_view
        self._out_of_view_count = torch.where(in_view, 0, self._out_of_view_count + 1)
        within = torch.linalg.norm(self._true_error, dim=-1) < self.E_THRESH
        self._in_thresh_streak = torch.where(within & in_view, self._in_thresh_streak + 1, 0)
        low = torch.tensor(self.WORKSPACE_LOW, device=self.device)
        high = torch.tensor(self.WORKSPACE_HIGH, device=self.device)
        self._inside_workspace = ((camera.p >= low) & (camera.p <= high)).all(-1)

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
            within_threshold=error_norm < self.E_THRESH,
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
        return dict(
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

    def get_sensor_params(self) -> dict:
        """ManiSkill's camera parameters, copied (ManiSkill returns its cached intrinsics tensor itself)."""
        return {uid: {k: v.clone() for k, v in params.items()} for uid, params in super().get_sensor_params().items()}

    @property
    def template(self) -> torch.Tensor:
        """(num_envs, 32, 32, 3) uint8 crop of the goal image around its centre."""
        lo = WRIST_CAMERA_SIZE // 2 - TEMPLATE_SIZE // 2
        return self.goal_image[:, lo:lo + TEMPLATE_SIZE, lo:lo + TEMPLATE_SIZE]
