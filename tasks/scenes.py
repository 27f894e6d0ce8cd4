"""The two scene styles of UR5eVisualServo-v1, as ManiSkill-style scene builders bound to the task.

``FlatScene`` (variants ``default``, ``uncalibrated``) and ``TexturedScene`` (``realistic``,
``hard``) build the table, the objects (target first) and the clutter at reconfiguration, and
move the table and the clutter at reset; the task samples where the objects go. What each scene
shows is described in tasks/visual_servo.py's module docstring. Lengths are metres in the robot
base frame (table top at z = 0); per-env arrays are (num_envs, ...), object j = 0 the target.
"""

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import sapien
import torch
from mani_skill.envs.utils.randomization.batched_rng import BatchedRNG
from mani_skill.utils import common
from mani_skill.utils.structs import Actor, Pose

from tasks import realistic_scene as rs
from tasks.textures import render_texture, texture_bank

if TYPE_CHECKING:
    from tasks.visual_servo import UR5eVisualServoEnv

OBJECT_KINDS = ("box", "sphere", "cylinder", "capsule")
"""Object kinds of the flat scenes (index = ``object_kinds`` value)."""
PARKED_Z = 0.5
"""Height (m) at which objects are built, out of view, before the first reset places them."""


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


def clutter_parking(k: int) -> tuple[float, float, float]:
    """Position (m) where clutter strip k waits under the table, out of sight."""
    return (0.45, 0.0, -1.0 - 0.1 * k)


def object_name(j: int) -> str:
    """Name of object j of the layout: ``target`` first, then ``distractor_<j - 1>``."""
    return "target" if j == 0 else f"distractor_{j - 1}"


@dataclass
class BuiltScene:
    """What a scene builder made at reconfiguration."""
    table: Actor
    objects: list[Actor]
    """Target first, then the distractors."""
    clutter: list[Actor]
    """Flat strips shown in the servo phase only (parked under the table otherwise)."""
    kinds: np.ndarray
    """(num_envs, n_obj) int: index into the scene's kinds."""
    colours: np.ndarray
    """(num_envs, n_obj, 3) base colours (flat) or texture tints (textured) in [0, 1]."""
    rest_z: np.ndarray
    """(num_envs, n_obj) height (m) of each object's centre when it rests on the table."""


class FlatScene:
    """Uniform table (a box below z = 0, static) and plain-coloured primitives; no clutter.

    A uniform table is translation invariant, so it never moves."""

    KINDS = OBJECT_KINDS
    textured = False
    """Whether tables and objects are textured (and clutter may be added)."""

    def __init__(self, env: "UR5eVisualServoEnv"):
        self.env = env

    def build(self, rng: BatchedRNG) -> BuiltScene:
        """Table, then 1 + num_distractors primitives of random kind, size and colour; with
        probability ``env.same_colour_prob`` a distractor copies the target's colour."""
        env = self.env
        table = env.scene.create_actor_builder()
        table.add_box_visual(half_size=[0.6, 0.6, 0.02], material=sapien.render.RenderMaterial(
            base_color=[*env.TABLE_COLOUR, 1.0], roughness=0.9))
        table.initial_pose = sapien.Pose(p=[0.45, 0.0, -0.02])
        table = table.build_static(name="table")

        n_obj = 1 + env.num_distractors
        kinds = rng.randint(0, len(self.KINDS), size=n_obj)
        sizes = rng.uniform(0.0, 1.0, size=(n_obj, 3))  # fractions, mapped to metres per kind
        colours = np.stack([random_colours(r, n_obj) for r in rng.rngs])
        same = rng.uniform(0, 1, size=n_obj) < env.same_colour_prob
        same[:, 0] = False
        colours[same] = np.repeat(colours[:, :1], n_obj, 1)[same]
        rest_z = np.zeros((env.num_envs, n_obj))
        objects = []
        for j in range(n_obj):
            per_env = []
            for i in range(env.num_envs):
                kind = self.KINDS[kinds[i, j]]
                dims = rs.object_dimensions(kind, sizes[i, j])
                rest_z[i, j] = rs.rest_height(kind, dims)
                per_env.append(self._build_primitive(kind, dims, colours[i, j], i, f"object_{j}_env_{i}",
                                                     z=PARKED_Z + 0.1 * j))
            objects.append(Actor.merge(per_env, name=object_name(j)))
        return BuiltScene(table=table, objects=objects, clutter=[], kinds=kinds, colours=colours, rest_z=rest_z)

    def _build_primitive(self, kind: str, dims: dict, colour: np.ndarray, env: int, name: str, z: float) -> Actor:
        """One kinematic plain-coloured primitive in sub-scene ``env``, parked at height z (m)."""
        builder = self.env.scene.create_actor_builder()
        material = sapien.render.RenderMaterial(base_color=[*colour, 1.0], roughness=0.6)
        if kind == "cylinder":  # SAPIEN's cylinder primitive lies along x: stand it up
            builder.add_cylinder_visual(radius=dims["radius"], half_length=dims["half_length"], material=material,
                                        pose=sapien.Pose(q=[np.sqrt(0.5), 0, np.sqrt(0.5), 0]))
        else:
            rs.add_object_visual(builder, kind, dims, material)
        builder.set_scene_idxs([env])
        builder.initial_pose = sapien.Pose(p=[0.45, 0.0, z])
        return builder.build_kinematic(name=name)

    def move_table(self, env_idx: torch.Tensor, shift: torch.Tensor):
        """The uniform table stays where it is."""

    def place_clutter(self, env_idx: torch.Tensor, rng: BatchedRNG, xy: np.ndarray):
        """Flat scenes have no clutter."""

    def extra(self) -> dict:
        """No observation entries of its own."""
        return {}


class TexturedScene:
    """Photograph- or pattern-textured table top (kinematic, moved with the layout in the template
    phase), textured primitives and cards, and ``env.num_clutter`` clutter strips."""

    KINDS = rs.REALISTIC_KINDS
    textured = True

    def __init__(self, env: "UR5eVisualServoEnv"):
        self.env = env
        self.object_textures: torch.Tensor | None = None
        """(num_envs, n_obj) long: index of each object's texture in ``texture_bank().object_images``."""
        self.occluder_cover: torch.Tensor | None = None
        """(num_envs,) fraction of the target footprint's diameter covered by strip 0 (0: no occluder)."""
        self._footprint: np.ndarray | None = None
        """(num_envs, n_obj) radius (m) of each object's top-down silhouette."""
        self._clutter_half: np.ndarray | None = None
        """(num_envs, num_clutter, 2) half length and half width (m) of each strip."""

    def build(self, rng: BatchedRNG) -> BuiltScene:
        """Table, then the objects (distractors of the target's texture family with probability
        ``env.SAME_FAMILY_PROB``), then the clutter strips."""
        env = self.env
        bank = texture_bank()
        n_obj, n_tex = 1 + env.num_distractors, len(bank.object_images)
        table = self._build_table(rng)
        kinds = rng.randint(0, len(self.KINDS), size=n_obj)
        sizes = rng.uniform(0.0, 1.0, size=(n_obj, 3))
        textures = rng.randint(0, n_tex, size=n_obj)
        same_family = rng.uniform(0, 1, size=n_obj) < env.SAME_FAMILY_PROB
        for i, r in enumerate(rng.rngs):
            members = np.setdiff1d(bank.family_members(bank.object_families[textures[i, 0]]), textures[i, :1])
            for j in np.flatnonzero(same_family[i, 1:]) + 1:
                textures[i, j] = members[r.randint(len(members))]
        tints = self._texture_tints(rng, textures)
        rest_z = np.zeros((env.num_envs, n_obj))
        footprint = np.zeros((env.num_envs, n_obj))
        objects = []
        for j in range(n_obj):
            per_env = []
            for i in range(env.num_envs):
                kind = self.KINDS[kinds[i, j]]
                dims = rs.object_dimensions(kind, sizes[i, j])
                rest_z[i, j], footprint[i, j] = rs.rest_height(kind, dims), rs.footprint_radius(kind, dims)
                per_env.append(self._build_textured(kind, dims, bank.object_images[textures[i, j]], tints[i, j], i,
                                                    f"object_{j}_env_{i}", z=PARKED_Z + 0.1 * j))
            objects.append(Actor.merge(per_env, name=object_name(j)))
        clutter = self._build_clutter(rng)
        self.object_textures = common.to_tensor(textures, device=env.device).long()
        self.occluder_cover = torch.zeros(env.num_envs, device=env.device)
        self._footprint = footprint
        return BuiltScene(table=table, objects=objects, clutter=clutter, kinds=kinds, colours=tints, rest_z=rest_z)

    def _build_table(self, rng: BatchedRNG) -> Actor:
        """One table top per env at ``env.TABLE_CENTRE``: a tinted table image repeated (mirrored, so
        without seams) every TABLE_TILE_RANGE m from a random offset."""
        env = self.env
        bank = texture_bank()
        tables = []
        for i, r in enumerate(rng.rngs):
            texture = render_texture(bank.table_images[r.randint(len(bank.table_images))], 1 - r.uniform(0, 0.45, 3),
                                     address_mode="mirror", mipmap_levels=7)
            shape = rs.table_top_mesh(0.6, r.uniform(*env.TABLE_TILE_RANGE), r.uniform(0, 1, 2),
                                      rs.textured_material(texture))
            builder = env.scene.create_actor_builder()
            builder.set_scene_idxs([i])
            builder.initial_pose = sapien.Pose(p=env.TABLE_CENTRE)
            tables.append(builder.build_kinematic(name=f"table_env_{i}"))
            rs.attach_shape(tables[-1], shape)
        return Actor.merge(tables, name="table")

    def _build_clutter(self, rng: BatchedRNG) -> list[Actor]:
        """``env.num_clutter`` textured strips (3.6-6 cm x 1.2-2.4 cm), parked under the table."""
        env = self.env
        bank = texture_bank()
        sizes = rng.uniform(0.0, 1.0, size=(env.num_clutter, 2))
        textures = rng.randint(0, len(bank.object_images), size=env.num_clutter)
        tints = self._texture_tints(rng, textures)
        self._clutter_half = np.stack([0.018 + 0.012 * sizes[..., 0], 0.006 + 0.006 * sizes[..., 1]], -1)
        clutter = []
        for k in range(env.num_clutter):
            per_env = [self._build_textured("card", dict(half_size=[*self._clutter_half[i, k], rs.CARD_HALF_THICKNESS]),
                                            bank.object_images[textures[i, k]], tints[i, k], i,
                                            f"clutter_{k}_env_{i}", z=clutter_parking(k)[2])
                       for i in range(env.num_envs)]
            clutter.append(Actor.merge(per_env, name=f"clutter_{k}"))
        return clutter

    @staticmethod
    def _texture_tints(rng: BatchedRNG, textures: np.ndarray) -> np.ndarray:
        """(num_envs, n, 3) base colours for object textures ``textures`` (num_envs, n): a mild tint
        (each channel in [0.7, 1]) for colour images, a saturated paint for grey photographs."""
        mild = 1 - rng.uniform(0, 0.3, size=(textures.shape[1], 3))
        paint = np.stack([random_colours(r, textures.shape[1]) for r in rng.rngs])
        grey = np.asarray(texture_bank().object_grey)[textures]
        return np.where(grey[..., None], paint, mild)

    def _build_textured(self, kind: str, dims: dict, image: np.ndarray, tint, env: int, name: str, z: float) -> Actor:
        """One kinematic object of ``kind`` in sub-scene ``env`` (parked at height z, m) showing
        ``image`` (HxWx3 uint8) tinted by ``tint``."""
        builder = self.env.scene.create_actor_builder()
        material = rs.textured_material(render_texture(image, tint))
        mesh = rs.add_object_visual(builder, kind, dims, material)
        builder.set_scene_idxs([env])
        builder.initial_pose = sapien.Pose(p=[0.45, 0.0, z])
        actor = builder.build_kinematic(name=name)
        if mesh is not None:
            rs.attach_shape(actor, mesh)
        return actor

    def move_table(self, env_idx: torch.Tensor, shift: torch.Tensor):
        """Put the reset envs' tables at TABLE_CENTRE + ``shift`` (len(env_idx), 2) m, so the template
        phase moves the whole scene rigidly (a textured table is not translation invariant)."""
        env = self.env
        p = torch.tensor(env.TABLE_CENTRE, device=env.device).repeat(len(env_idx), 1)
        p[:, :2] += shift
        env.table.set_pose(Pose.create_from_pq(p))
        env.sync_gpu_state()

    def place_clutter(self, env_idx: torch.Tensor, rng: BatchedRNG, xy: np.ndarray):
        """Servo-phase clutter: with probability OCCLUDER_PROB strip 0 lies across the target (just above
        its top), covering a fraction in OCCLUDER_COVER_RANGE of its footprint's diameter; the others
        (and strip 0 otherwise) lie flat on free table space, each slightly higher than the previous so
        overlapping strips never z-fight. ``xy`` (b, n_obj, 2) are the objects' places (m)."""
        env = self.env
        b, n = len(env_idx), env.num_clutter
        pose = np.zeros((b, n, 7))
        pose[..., 3] = 1.0
        cover = np.zeros(b)
        home = env.home_ground_xy()
        for row, (i, r) in enumerate(zip(env_idx.tolist(), rng.rngs)):
            footprint, top = self._footprint[i], 2 * env.object_rest_z[i].cpu().numpy()
            for k in range(n):
                half = self._clutter_half[i, k]
                angle = r.uniform(0, 2 * np.pi)
                if k == 0 and r.uniform() < env.OCCLUDER_PROB:
                    cover[row] = r.uniform(*env.OCCLUDER_COVER_RANGE)
                    offset = half[1] + footprint[0] * (1 - 2 * cover[row])
                    centre = xy[row, 0] + offset * np.array([np.cos(angle), np.sin(angle)])
                    z = top[0] + rs.CARD_HALF_THICKNESS + 2e-4
                    heading = angle + np.pi / 2  # the strip's long side across the offset direction
                else:
                    centre, z, heading = self._free_table_spot(r, home, xy[row], footprint, np.hypot(*half))
                    z += (1 + 2.5 * k) * rs.CARD_HALF_THICKNESS
                pose[row, k, :3] = [*centre, z]
                pose[row, k, 3:] = [np.cos(heading / 2), 0, 0, np.sin(heading / 2)]
        pose_t = common.to_tensor(pose, device=env.device).float()
        for k, item in enumerate(env.clutter):
            item.set_pose(Pose.create_from_pq(pose_t[:, k, :3], pose_t[:, k, 3:]))
        self.occluder_cover[env_idx] = common.to_tensor(cover, device=env.device).float()
        env.sync_gpu_state()

    def _free_table_spot(self, rng: np.random.RandomState, home: np.ndarray, xy: np.ndarray, footprint: np.ndarray,
                         radius: float, tries: int = 50):
        """(centre xy, z = 0, heading) of a strip of bounding radius ``radius`` (m) within the variant's
        spawn square around ``home`` (m), clear of every object footprint; after ``tries`` misses the
        strip is parked under the table."""
        half = self.env.variant_config.spawn_half_range
        for _ in range(tries):
            centre = home + rng.uniform(-half, half, 2)
            if np.all(np.linalg.norm(xy - centre, axis=-1) >= footprint + radius + 0.005):
                return centre, 0.0, rng.uniform(-np.pi, np.pi)
        return home, -1.0, 0.0

    def extra(self) -> dict:
        """Observation entries of the textured scenes (cloned: buffers change in place at reset)."""
        return dict(occluder_cover=self.occluder_cover.clone(), object_textures=self.object_textures.clone())
