"""Texture images for the realistic scenes: crops of real photographs and procedural patterns.

**Photographs.** scikit-image ships a few sample photographs inside its wheel
(``skimage/data/*.png``); ``skimage.data.<name>()`` reads them from the installed package, with no
download. ``PHOTO_SOURCES`` lists the ones used here (all CC0 or public domain; sources and
licences in docs/design.md, "Realistic scenes"). Grey photographs are replicated to RGB; the
scene tints them through the material's base colour.

**Procedural.** ``noise`` (fractal value noise between two colours), ``stripes`` (square-wave
stripes at a random angle and period) and ``checkers`` (a rotated checkerboard).

**Families.** Every texture belongs to a family: ``photo:<source>`` or one of the procedural
kinds. A distractor "of the target's family" gets another texture of the same family (another
crop of the same photograph, or another pattern of the same kind), so it looks alike without
being a copy. Grey photographs are painted with a saturated colour by the scene (a mild tint
would leave them as grey as the brick, gravel and grass table tops).

``texture_bank()`` builds one fixed, seeded set of images per process (``BANK_SEED``): episodes
choose among them (and a tint), so per-episode scene randomness stays in the task's RNG and no
texture is generated at reset. ``render_texture()`` uploads one tinted image as a SAPIEN
``RenderTexture2D`` (about ten per scene, at reconfiguration).
"""

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

PHOTO_SOURCES = ("astronaut", "chelsea", "coffee", "rocket", "coins", "camera", "immunohistochemistry",
                 "brick", "grass", "gravel")
"""scikit-image sample photographs used for object and card textures."""
TABLE_PHOTO_SOURCES = ("brick", "gravel", "grass", "coffee")
"""Photographs used for the table top (surface-like ones; ``coffee`` contributes wood grain)."""
PROCEDURAL_KINDS = ("noise", "stripes", "checkers")
OBJECT_TEXTURE_PX = 128
TABLE_TEXTURE_PX = 512
CROPS_PER_PHOTO = 4
PATTERNS_PER_KIND = 8
TABLE_TEXTURES_PER_SOURCE = 2
BANK_SEED = 20261214


@dataclass(frozen=True)
class TextureBank:
    """Fixed texture images. ``object_images[k]`` (128x128x3 uint8) has family ``object_families[k]``
    (``object_grey[k]``: it is a grey photograph); ``table_images[k]`` (512x512x3 uint8) has family
    ``table_families[k]``."""

    object_images: tuple
    object_families: tuple
    object_grey: tuple
    table_images: tuple
    table_families: tuple

    def family_members(self, family: str) -> np.ndarray:
        """Indices of the object textures of ``family``."""
        return np.flatnonzero(np.asarray(self.object_families) == family)


def load_photo(name: str) -> np.ndarray:
    """HxWx3 uint8 scikit-image sample photograph (grey ones replicated to RGB)."""
    import skimage.data

    image = getattr(skimage.data, name)()
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    return np.ascontiguousarray(image[..., :3])


def random_crop(image: np.ndarray, rng: np.random.RandomState, size: int, min_frac: float = 0.3,
                max_frac: float = 0.7) -> np.ndarray:
    """A square crop of side ``min_frac``-``max_frac`` of the shorter image side, resized to ``size``."""
    short = min(image.shape[:2])
    side = int(short * rng.uniform(min_frac, max_frac))
    y = rng.randint(0, image.shape[0] - side + 1)
    x = rng.randint(0, image.shape[1] - side + 1)
    return cv2.resize(image[y:y + side, x:x + side], (size, size), interpolation=cv2.INTER_AREA)


def _two_colours(rng: np.random.RandomState) -> tuple[np.ndarray, np.ndarray]:
    """Two RGB colours in [0, 1] with a clear brightness difference."""
    a = rng.uniform(0.0, 1.0, 3)
    b = rng.uniform(0.0, 1.0, 3)
    if abs(a.mean() - b.mean()) < 0.3:
        b = np.clip(1.0 - a + rng.uniform(-0.1, 0.1, 3), 0, 1)
    return a, b


def _blend(weight: np.ndarray, colours: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(H, W) weights in [0, 1] -> (H, W, 3) uint8 mix of the two colours."""
    a, b = colours
    return np.round(255 * (a + (b - a) * weight[..., None])).astype(np.uint8)


def procedural_image(kind: str, rng: np.random.RandomState, size: int) -> np.ndarray:
    """(size, size, 3) uint8 procedural texture of ``kind`` in PROCEDURAL_KINDS."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    if kind == "noise":
        weight = np.zeros((size, size))
        amplitude, cells = 1.0, rng.randint(3, 7)
        for _ in range(4):  # octaves of bilinearly upsampled random grids
            grid = rng.uniform(0, 1, (cells + 1, cells + 1)).astype(np.float32)
            weight += amplitude * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
            amplitude, cells = amplitude * 0.5, cells * 2
        weight = (weight - weight.min()) / max(np.ptp(weight), 1e-9)
    elif kind in ("stripes", "checkers"):
        angle = rng.uniform(0, np.pi)
        period = rng.uniform(size / 10, size / 3)
        u = (xx * np.cos(angle) + yy * np.sin(angle)) / period
        weight = (np.floor(u) % 2).astype(np.float64)
        if kind == "checkers":
            v = (-xx * np.sin(angle) + yy * np.cos(angle)) / period
            weight = (np.floor(u) + np.floor(v)) % 2
    else:
        raise ValueError(f"unknown procedural texture {kind!r}; choose from {PROCEDURAL_KINDS}")
    return _blend(weight, _two_colours(rng))


@lru_cache(maxsize=1)
def texture_bank() -> TextureBank:
    """The process-wide fixed texture set (seeded by BANK_SEED; same images in every process)."""
    rng = np.random.RandomState(BANK_SEED)
    photos = {name: load_photo(name) for name in dict.fromkeys(PHOTO_SOURCES + TABLE_PHOTO_SOURCES)}
    object_images, object_families = [], []
    for name in PHOTO_SOURCES:
        for _ in range(CROPS_PER_PHOTO):
            object_images.append(random_crop(photos[name], rng, OBJECT_TEXTURE_PX))
            object_families.append(f"photo:{name}")
    for kind in PROCEDURAL_KINDS:
        for _ in range(PATTERNS_PER_KIND):
            object_images.append(procedural_image(kind, rng, OBJECT_TEXTURE_PX))
            object_families.append(kind)
    table_images, table_families = [], []
    for name in TABLE_PHOTO_SOURCES:
        for _ in range(TABLE_TEXTURES_PER_SOURCE):
            table_images.append(random_crop(photos[name], rng, TABLE_TEXTURE_PX, 0.8, 1.0))
            table_families.append(f"photo:{name}")
    for kind in ("noise", "stripes"):
        for _ in range(TABLE_TEXTURES_PER_SOURCE):
            table_images.append(procedural_image(kind, rng, TABLE_TEXTURE_PX))
            table_families.append(kind)
    grey = tuple(bool(np.all(im == im[..., :1])) and family.startswith("photo:")
                 for im, family in zip(object_images, object_families))
    return TextureBank(tuple(object_images), tuple(object_families), grey, tuple(table_images), tuple(table_families))


def render_texture(image: np.ndarray, tint, address_mode: str = "repeat", mipmap_levels: int = 5):
    """SAPIEN ``RenderTexture2D`` (sRGB colour, mipmapped so distant texture does not alias) of
    ``image`` (HxWx3 uint8) multiplied by the RGB ``tint`` in [0, 1]. SAPIEN's shaders take the albedo
    from the texture alone when a material has one (its ``base_color`` is then ignored), so a tint
    has to be baked into the pixels."""
    import sapien

    rgb = np.round(image.astype(np.float32) * np.asarray(tint, np.float32)).clip(0, 255).astype(np.uint8)
    rgba = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], -1)
    return sapien.render.RenderTexture2D(rgba, "R8G8B8A8Unorm", mipmap_levels=mipmap_levels,
                                         address_mode=address_mode, srgb=True)
