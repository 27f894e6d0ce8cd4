"""Geometry and materials of UR5eVisualServo-v1's objects: the sizes of every object kind (flat and
textured scenes alike) and the textured table, primitives, cards and clutter of the ``realistic``
scenes; the scene builders (tasks/scenes.py) assemble them, the task decides where they go.

A SAPIEN material with a ``base_color_texture`` takes its albedo from that texture alone, mapped
through the shape's UV coordinates (its ``base_color`` is ignored by SAPIEN's default G-buffer
shader), so tints are baked into the texture (``tasks/textures.py``). SAPIEN's built-in box, sphere
and capsule meshes carry UVs (each box face shows the whole texture); its cylinder mesh does not,
so textured cylinders and the table top are triangle meshes built here (``RenderShapeTriangleMesh``
with UVs, attached in a ``RenderBodyComponent`` the way ManiSkill builds its ground,
``mani_skill.utils.building.ground``).
Sizes are metres; every object's frame is at its centre, z up, resting on the table at z = rest height.
"""

import numpy as np
import sapien

REALISTIC_KINDS = ("box", "sphere", "cylinder", "capsule", "card")
"""Object kinds of the realistic scenes (index = ``object_kinds`` value); the first four are the
default scenes' primitives, ``card`` a flat textured card lying on the table."""
CARD_HALF_THICKNESS = 0.0008


def textured_material(texture) -> sapien.render.RenderMaterial:
    """Matte material showing ``texture`` (a ``RenderTexture2D``)."""
    material = sapien.render.RenderMaterial(roughness=0.8)
    material.base_color_texture = texture
    return material


def _lerp(a: float, b: float, t: float) -> float:
    return a + (b - a) * t


def object_dimensions(kind: str, u: np.ndarray) -> dict:
    """Dimensions (m) of an object of ``kind`` from fractions ``u`` in [0, 1]^3 (the default scenes'
    ranges for the primitives; cards 2.2-3.6 cm a side, so every target fits the 32 px template)."""
    if kind == "box":
        return dict(half_size=[_lerp(0.008, 0.014, u[0]), _lerp(0.008, 0.014, u[1]), _lerp(0.008, 0.016, u[2])])
    if kind == "sphere":
        return dict(radius=_lerp(0.009, 0.014, u[0]))
    if kind == "cylinder":
        return dict(radius=_lerp(0.008, 0.013, u[0]), half_length=_lerp(0.008, 0.016, u[1]))
    if kind == "capsule":
        return dict(radius=_lerp(0.006, 0.009, u[0]), half_length=_lerp(0.006, 0.011, u[1]))
    if kind == "card":
        return dict(half_size=[_lerp(0.011, 0.018, u[0]), _lerp(0.011, 0.018, u[1]), CARD_HALF_THICKNESS])
    raise ValueError(f"unknown object kind {kind!r}; choose from {REALISTIC_KINDS}")


def rest_height(kind: str, dims: dict) -> float:
    """Height (m) of the object's centre when it rests on the table."""
    if kind in ("box", "card"):
        return dims["half_size"][2]
    if kind == "cylinder":
        return dims["half_length"]
    return dims["radius"]


def footprint_radius(kind: str, dims: dict) -> float:
    """Radius (m) of the circle around the object's top-down silhouette."""
    if kind in ("box", "card"):
        return float(np.hypot(*dims["half_size"][:2]))
    if kind == "capsule":
        return dims["radius"] + dims["half_length"]
    return dims["radius"]


def cylinder_mesh(radius: float, half_length: float, material, segments: int = 32):
    """Upright (axis z) closed cylinder as a textured triangle mesh: each cap shows the texture's
    inscribed disc, the side wraps the texture once around."""
    angle = np.linspace(0, 2 * np.pi, segments + 1)
    ring = np.stack([radius * np.cos(angle), radius * np.sin(angle)], -1)
    vertices, normals, uvs, triangles = [], [], [], []
    for z, sign in ((half_length, 1.0), (-half_length, -1.0)):  # caps: centre + ring
        base = len(vertices)
        vertices += [[0, 0, z]] + [[x, y, z] for x, y in ring]
        normals += [[0, 0, sign]] * (segments + 2)
        uvs += [[0.5, 0.5]] + [[0.5 + 0.5 * np.cos(a), 0.5 - 0.5 * np.sin(a)] for a in angle]
        for k in range(segments):
            tri = [base, base + 1 + k, base + 2 + k]
            triangles.append(tri if sign > 0 else tri[::-1])
    base = len(vertices)
    for (x, y), a in zip(ring, angle):  # side: a column of two vertices per angle
        vertices += [[x, y, half_length], [x, y, -half_length]]
        normals += [[np.cos(a), np.sin(a), 0]] * 2
        uvs += [[a / (2 * np.pi), 0.0], [a / (2 * np.pi), 1.0]]
    for k in range(segments):
        top, bottom, next_top, next_bottom = base + 2 * k, base + 2 * k + 1, base + 2 * k + 2, base + 2 * k + 3
        triangles += [[top, bottom, next_bottom], [top, next_bottom, next_top]]
    return sapien.render.RenderShapeTriangleMesh(
        vertices=np.asarray(vertices, np.float32), triangles=np.asarray(triangles, np.uint32),
        normals=np.asarray(normals, np.float32), uvs=np.asarray(uvs, np.float32), material=material)


def table_top_mesh(half_size: float, tile: float, uv_offset, material):
    """Square (2 * half_size m a side) upward-facing quad at z = 0, its texture repeated every
    ``tile`` m from ``uv_offset`` (texture units)."""
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float32) * half_size
    vertices = np.concatenate([corners, np.zeros((4, 1), np.float32)], -1)
    uvs = corners / tile + np.asarray(uv_offset, np.float32)
    return sapien.render.RenderShapeTriangleMesh(
        vertices=vertices, triangles=np.array([[0, 1, 2], [0, 2, 3]], np.uint32),
        normals=np.tile(np.float32([0, 0, 1]), (4, 1)), uvs=uvs.astype(np.float32), material=material)


def add_object_visual(builder, kind: str, dims: dict, material):
    """Add the visual of an object to ``builder``; returns the mesh shape to attach after building
    (textured cylinders) or None."""
    if kind in ("box", "card"):
        builder.add_box_visual(half_size=dims["half_size"], material=material)
    elif kind == "sphere":
        builder.add_sphere_visual(radius=dims["radius"], material=material)
    elif kind == "capsule":
        builder.add_capsule_visual(radius=dims["radius"], half_length=dims["half_length"], material=material)
    elif kind == "cylinder":
        return cylinder_mesh(dims["radius"], dims["half_length"], material)
    else:
        raise ValueError(f"unknown object kind {kind!r}; choose from {REALISTIC_KINDS}")
    return None


def attach_shape(actor, shape) -> None:
    """Attach a render shape to every entity of a built ManiSkill actor (as ManiSkill's ground does)."""
    for entity in actor._objs:
        component = sapien.render.RenderBodyComponent()
        component.attach(shape)
        entity.add_component(component)
