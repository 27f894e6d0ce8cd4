"""Why a deep-feature match went where it did: the record the NCC matchers' ``explain`` returns, and
the score a matcher gave the true target's place, for pictures of misses and failed episodes.

Pixels follow ``base`` (caller's px). Score maps follow the matchers' grids: cell (p, q) of a map for a
(h, w) px template (in the matcher's possibly enlarged image) has the template's centre at
x = (q * stride + w / 2) / enlarge, y = (p * stride + h / 2) / enlarge.
"""

import math
from dataclasses import dataclass

import numpy as np
import torch

TARGET_RADIUS_PX = 4.0
"""How far (caller's px) from the true target's centre a place still counts as the target's place, at
least one cell of the grid: a partly hidden target's visible centre, or a match refined to sub-cell
precision, lies a few px off it."""


@dataclass
class MatchExplanation:
    """Why a match went where it did, for one image against one template (the NCC matchers' ``explain``).

    match: (x, y, score, sigma) px, as ``match_with_scale`` (sigma 1 for matchers without a scale search);
    scale: index into the matcher's ``scales`` nearest sigma; part_names: the template's parts
    (``hierarchical.PART_NAMES``; ``("whole",)`` for a template scored whole); part_scores: per layer used
    (its module name), each part's NCC at the match's place on that layer's grid, at that scale, on the
    first grid (before look-alikes and verification), the fused score taking the best part per layer;
    look_alike_boxes: (n, 4) x, y, w, h (px of the template's context picture) of the look-alikes cut out
    (none without context); look_alike_scores: each one's fused NCC at the match's place on the first grid,
    ``LookAlikes.weight`` times the best of which was subtracted there; first_grid_score: the best first-grid
    score (any scale, after the look-alikes) within ``TARGET_RADIUS_PX`` of the match, the same measure as
    target_score, so the two compare even where a verification on a finer grid moved the match or set its
    score; target_score: that best score near the true target's centre, when it was given (None: not
    given; -inf: no template fits there, at the image border). Below first_grid_score, the first grid
    preferred the match's place to the target's; above it, the verification moved the match off a target
    the first grid preferred; escalated: with a cascade (``HierarchicalNCCMatcher``'s ``cascade``), whether
    the frame went past the whole template's first pass (False: that pass's match stood, and the scores
    above are the whole template's); None: no cascade."""
    match: tuple[float, float, float, float]
    scale: int
    part_names: tuple[str, ...]
    part_scores: dict[str, list[float]]
    look_alike_boxes: list[tuple[float, float, float, float]]
    look_alike_scores: list[float]
    first_grid_score: float
    target_score: float | None = None
    escalated: bool | None = None

    def best_parts(self) -> dict[str, str]:
        """Per layer, the name of the part that scored the match's place."""
        return {tap: self.part_names[max(range(len(scores)), key=scores.__getitem__)]
                for tap, scores in self.part_scores.items()}


def best_score_near(maps: list[torch.Tensor], sizes: list[tuple[int, int]], stride: int, enlarge: float,
                    point_px: tuple[float, float], radius_px: float = TARGET_RADIUS_PX) -> float:
    """The highest score of one image's per-scale maps (each (H', W'), for a template of ``sizes[k]`` px
    (h, w) in the enlarged image; ``stride`` px per cell there) over the places whose template centre lies
    within ``radius_px`` (caller's px; at least one cell) of ``point_px`` (x, y): -inf if none lies on
    the maps."""
    x, y = point_px
    radius = max(radius_px, stride / enlarge)
    best = -math.inf
    for scores, (h, w) in zip(maps, sizes):
        rows = (torch.arange(scores.shape[-2], dtype=torch.float64) * stride + h / 2) / enlarge
        cols = (torch.arange(scores.shape[-1], dtype=torch.float64) * stride + w / 2) / enlarge
        near = (rows[:, None] - y) ** 2 + (cols[None, :] - x) ** 2 <= radius ** 2
        if near.any():
            best = max(best, float(scores.double()[near].max()))
    return best


def place_cell(x: float, y: float, stride: int, size: tuple[int, int], enlarge: float,
               valid: tuple[int, int]) -> tuple[int, int]:
    """The (row, col) cell, within ``valid`` (rows, cols), of a (h, w) = ``size`` px template whose centre is
    at caller's px (x, y), on a grid of ``stride`` px per cell in an image enlarged by ``enlarge`` (the
    module docstring's geometry, inverted and rounded)."""
    cell = [round((coordinate * enlarge - side / 2) / stride) for coordinate, side in ((y, size[0]), (x, size[1]))]
    return tuple(min(max(0, c), n - 1) for c, n in zip(cell, valid))


def example_rows(hits: np.ndarray, n_rows: int) -> np.ndarray:
    """Frames to show: up to half of ``n_rows`` misses (``hits`` (N,) bool False), the rest hits, in order."""
    misses = np.flatnonzero(~hits)[:n_rows // 2]
    return np.concatenate([misses, np.flatnonzero(hits)[:n_rows - len(misses)]])
