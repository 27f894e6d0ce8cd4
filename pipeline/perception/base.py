"""The interface every template matcher shares, and the checks on its inputs.

Pixel convention (as in ``tasks``): continuous coordinates, origin at the top-left corner of the
image, pixel (row i, col j) covers [j, j+1) x [i, i+1). A match is the point (x, y) of the image
where the template's centre lies, so a template whose top-left pixel is (row r, col c) is found
at (c + w/2, r + h/2). ``score`` is the matcher's confidence (NCC for the NCC matchers). A matcher
that cannot locate the template (``lost``) returns x = y = NaN and score 0.

Templates are fixed over an episode: ``prepare`` turns them into whatever the matcher compares
against (features, keypoints) once, and ``match_batch`` accepts the prepared form on every step.
Where the templates were cut from larger pictures (the goal image, a video's first frame),
``prepare_in_context`` also gets those pictures (``TemplateContext``); a matcher that can use them
(``uses_context``) learns from them what else in the scene looks like its template.
"""

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch


def as_image_batch(images, name: str = "images") -> torch.Tensor:
    """Check that ``images`` is a (B, H, W, 3) uint8 tensor (or array) and return it as a tensor."""
    if isinstance(images, np.ndarray):
        images = torch.from_numpy(np.ascontiguousarray(images))
    if not isinstance(images, torch.Tensor):
        raise TypeError(f"{name} must be a torch tensor or numpy array, got {type(images).__name__}")
    if images.dtype != torch.uint8:
        raise TypeError(f"{name} must be uint8 RGB (0-255), got {images.dtype}; convert with "
                        "(x * 255).round().astype(np.uint8) if it is float in [0, 1]")
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (B, H, W, 3), got {tuple(images.shape)}")
    return images


def check_fits(image_hw: tuple[int, int], template_hw: tuple[int, int]) -> None:
    """Raise if a template of size ``template_hw`` (px) cannot be placed inside an image of ``image_hw``."""
    if template_hw[0] > image_hw[0] or template_hw[1] > image_hw[1]:
        raise ValueError(f"template {template_hw[0]}x{template_hw[1]} px is larger than the image "
                         f"{image_hw[0]}x{image_hw[1]} px; crop the template or use a larger image")


@dataclass
class TemplateContext:
    """The pictures templates were cut from, and where.

    images: (B, H, W, 3) uint8, one per template; boxes: (B, 4) float x, y, w, h in px of each
    template in its picture (``x, y``: the top-left corner, this module's pixel convention)."""
    images: torch.Tensor
    boxes: torch.Tensor


class TemplateMatcher:
    """Finds a template in images; subclasses implement ``prepare``, ``template_shape`` and ``match_prepared``."""

    name: str = "matcher"
    """Its preset's name where ``make_matcher`` built it (``config.MatcherConfig.name``)."""
    config: Any = None
    """The ``config.MatcherConfig`` that ``make_matcher`` built it from (None for one built directly)."""
    estimates_scale: bool = False
    """True if the matcher offers ``match_with_scale`` -> (B, 4) (x, y, score, scale)."""
    uses_context: bool = False
    """True if ``prepare_in_context`` uses the templates' pictures (otherwise it is ``prepare``)."""

    def prepare(self, templates: torch.Tensor) -> Any:
        """(B, h, w, 3) uint8 templates -> the matcher's cached form of them (one per episode)."""
        raise NotImplementedError

    def prepare_in_context(self, templates: torch.Tensor, context: TemplateContext) -> Any:
        """``prepare``, told which pictures the templates were cut from; ignored unless ``uses_context``."""
        return self.prepare(templates)

    def match_prepared(self, images: torch.Tensor, prepared: Any) -> torch.Tensor:
        """(B, H, W, 3) uint8 images against prepared templates -> (B, 3) float32 (x, y, score)."""
        raise NotImplementedError

    def template_shape(self, prepared: Any) -> tuple[int, int, int]:
        """(number of templates, h, w in pixels) of prepared templates."""
        raise NotImplementedError

    def match_batch(self, images, templates) -> torch.Tensor:
        """Locate each template in its image: (B, 3) float32 tensor of (x, y, score), x and y in pixels.

        ``templates`` is a (B, h, w, 3) uint8 tensor or the result of ``prepare``; a batch of one
        template is matched against every image. The result is on the device of ``images``."""
        images, prepared = self.checked_inputs(images, templates)
        return self.match_prepared(images, prepared).to(images.device)

    def checked_inputs(self, images, templates) -> tuple[torch.Tensor, Any]:
        """``match_batch``'s checks: images as a (B, H, W, 3) uint8 tensor, templates prepared."""
        images = as_image_batch(images)
        prepared = self.prepare(as_image_batch(templates, "templates")) if isinstance(
            templates, (torch.Tensor, np.ndarray)) else templates
        count, *template_hw = self.template_shape(prepared)
        if count not in (1, len(images)):
            raise ValueError(f"{count} templates for {len(images)} images: pass one template or one per image")
        check_fits(tuple(images.shape[1:3]), tuple(template_hw))
        return images, prepared

    def match(self, image: np.ndarray, template: np.ndarray) -> tuple[float, float, float]:
        """Locate an (h, w, 3) uint8 ``template`` in an (H, W, 3) uint8 ``image``: (x, y, score), x, y in px."""
        if not isinstance(image, np.ndarray) or not isinstance(template, np.ndarray):
            raise TypeError("match takes numpy arrays; use match_batch for tensors")
        if image.ndim != 3 or template.ndim != 3:
            raise ValueError(f"match takes one (H, W, 3) image and one (h, w, 3) template, got shapes "
                             f"{image.shape} and {template.shape}; use match_batch for batches")
        x, y, score = self.match_batch(image[None], template[None])[0].tolist()
        return x, y, score
