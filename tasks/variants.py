"""The variants of UR5eVisualServo-v1: one ``VariantConfig`` per variant in ``VARIANT_CONFIGS``.

Everything in which the variants differ is here (in the way ManiSkill tables per-robot settings
of a task, e.g. ``PICK_CUBE_CONFIGS``); the task (tasks/visual_servo.py, whose module docstring
says what each variant randomises and when it succeeds) reads ``VARIANT_CONFIGS[variant]`` and
calls its scene builder and camera model instead of testing the variant's name.
"""

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from tasks.scenes import FlatScene, TexturedScene


@dataclass(frozen=True)
class MountDraw:
    """Uniform ranges of the per-episode camera mount of the uncalibrated variants; a degenerate
    range fixes the value."""
    psi_range: tuple[float, float]
    """Rotation of the camera about its optical axis relative to the flange (deg)."""
    tilt_max: float
    """Largest tilt of the optical axis off the tool axis (deg); the tilt's azimuth is uniform."""
    focal_factor_range: tuple[float, float]
    """True focal length over the nominal one."""

    def __post_init__(self):
        if not (self.psi_range[0] <= self.psi_range[1] and 0 <= self.tilt_max
                and 0 < self.focal_factor_range[0] <= self.focal_factor_range[1]):
            raise ValueError(f"bad camera-mount ranges: psi {self.psi_range} deg (low <= high), tilt max "
                             f"{self.tilt_max} deg (>= 0), focal factor {self.focal_factor_range} (0 < low <= high)")

    def sample(self, seed: int) -> np.ndarray:
        """(4,) float64 (psi deg, tilt deg, tilt azimuth deg, focal factor) of the episode seeded
        ``seed``, from its own random stream ([seed, 2]) so that it leaves the scene's draws alone."""
        r = np.random.RandomState([int(seed), 2])
        return np.array([r.uniform(*self.psi_range), r.uniform(0.0, self.tilt_max), r.uniform(-180.0, 180.0),
                         r.uniform(*self.focal_factor_range)])


@dataclass(frozen=True)
class VariantConfig:
    """The settings in which one variant of the task differs from the others."""
    name: str
    control_mode: str
    """Default action space: ``pd_tool_vel`` (v_x, v_y) or ``pd_tool_vel_z`` (v_x, v_y, v_z)."""
    scene: type[FlatScene] | type[TexturedScene]
    """Scene builder: plain primitives on a uniform table, or textured table, objects and clutter."""
    num_clutter: int
    """Default number of servo-phase clutter strips (0, and nothing else, on flat scenes)."""
    spawn_half_range: float
    """Distractors (and clutter) spawn within +-this (m) of the table point under the home camera."""
    target_half_range: float
    """The target spawns within +-this (m) of that point."""
    start_height_range: tuple[float, float] | None
    """Camera height (m above the table) drawn for the start of the servo phase; None: the home
    pose (0.30 m). The goal height stays 0.30 m either way."""
    height_tol: float | None
    """Reward and success also need |camera z - goal z| < this (m); None: no height condition."""
    mount: MountDraw | None
    """Per-episode draw of the true camera's mount; None: the camera is ``camera_optical`` with the
    nominal intrinsics."""

    def with_overrides(self, control_mode: str | None = None, num_clutter: int | None = None,
                       mount_psi_range: tuple[float, float] | None = None, mount_tilt_max: float | None = None,
                       focal_factor_range: tuple[float, float] | None = None) -> "VariantConfig":
        """This variant with the task constructor's overrides applied (None: the variant's own),
        after checking that the variant takes them."""
        control_mode = control_mode if control_mode is not None else self.control_mode
        if self.start_height_range is not None and control_mode != "pd_tool_vel_z":
            raise ValueError(f"variant {self.name!r} draws the start height, so it needs the 3-axis action "
                             f"control_mode='pd_tool_vel_z' (got {control_mode!r})")
        mount_overrides = {name: value for name, value in (
            ("mount_psi_range", mount_psi_range), ("mount_tilt_max", mount_tilt_max),
            ("focal_factor_range", focal_factor_range)) if value is not None}
        mount = self.mount
        if mount_overrides:
            if mount is None:
                raise ValueError(f"{', '.join(mount_overrides)} only apply to the variants {UNCALIBRATED_VARIANTS} "
                                 f"(got variant={self.name!r})")
            mount = MountDraw(
                psi_range=tuple(mount_psi_range) if mount_psi_range is not None else mount.psi_range,
                tilt_max=float(mount_tilt_max) if mount_tilt_max is not None else mount.tilt_max,
                focal_factor_range=(tuple(focal_factor_range) if focal_factor_range is not None
                                    else mount.focal_factor_range))
        num_clutter = num_clutter if num_clutter is not None else self.num_clutter
        if num_clutter < 0 or (not self.scene.textured and num_clutter > 0):
            raise ValueError(f"num_clutter must be >= 0 and is only available with the variants "
                             f"{REALISTIC_SCENE_VARIANTS} (got {num_clutter} with variant={self.name!r})")
        return replace(self, control_mode=control_mode, num_clutter=num_clutter, mount=mount)


_DEFAULT = VariantConfig(
    name="default", control_mode="pd_tool_vel", scene=FlatScene, num_clutter=0, spawn_half_range=0.11,
    target_half_range=0.11, start_height_range=None, height_tol=None, mount=None)
_REALISTIC = VariantConfig(
    name="realistic", control_mode="pd_tool_vel_z", scene=TexturedScene, num_clutter=3,
    spawn_half_range=0.10,  # the target starts in view from the lowest start height
    target_half_range=0.10, start_height_range=(0.22, 0.42), height_tol=0.01, mount=None)
_MOUNT = MountDraw(psi_range=(-180.0, 180.0), tilt_max=3.0, focal_factor_range=(0.8, 1.25))

VARIANT_CONFIGS: dict[str, VariantConfig] = {
    "default": _DEFAULT,
    "realistic": _REALISTIC,
    # Target in view at depth 0.284 m for k <= 1.25, any psi and a 3 deg tilt (inscribed radius of
    # the view 0.131 - 0.015 m >= 0.075 * sqrt(2) + 0.01 m).
    "uncalibrated": replace(_DEFAULT, name="uncalibrated", target_half_range=0.075, mount=_MOUNT),
    # The same from the realistic scenes' lowest start (depth 0.19 m: 0.088 - 0.010 m).
    "hard": replace(_REALISTIC, name="hard", target_half_range=0.05, mount=_MOUNT),
}
"""Each variant's settings, by name (the ``variant`` argument of ``gym.make(ENV_ID, ...)``)."""

VARIANTS = tuple(VARIANT_CONFIGS)
"""Task conditions selectable with ``gym.make(ENV_ID, variant=...)``."""
Variant = Literal[VARIANTS]
"""A variant name, as a type (command lines list the choices)."""
CONTROL_MODES = {name: config.control_mode for name, config in VARIANT_CONFIGS.items()}
"""The action space of each variant: (v_x, v_y), or (v_x, v_y, v_z) where the start height varies."""
REALISTIC_SCENE_VARIANTS = tuple(name for name, config in VARIANT_CONFIGS.items() if config.scene.textured)
"""Variants on the textured scenes with a drawn start height."""
UNCALIBRATED_VARIANTS = tuple(name for name, config in VARIANT_CONFIGS.items() if config.mount is not None)
"""Variants whose camera mount and focal length are drawn per episode."""


def variant_action_dim(variant: str, control_mode: str | None = None) -> int:
    """Action size of ``variant`` under ``control_mode`` (None: the variant's own): 3 with v_z, else 2."""
    return 3 if (control_mode or CONTROL_MODES[variant]) == "pd_tool_vel_z" else 2
