"""The scale error e_s by registering the wrist image on the goal image (3-axis servo state).

Why not the template alone: at the goal, 1 cm of camera height changes the target's image size by
about 3.5 %, one pixel across the 32 px template. The hierarchical matcher's scale estimate (NCC
peak over template scales) is good to about 0.07 in log sigma (2 cm) there, and flat within
+-1 cm of the goal (measured: docs/design.md, "Height from the goal image"). A window of the goal
image several times the template's side measures the same ratio from many more pixels.

Geometry: the camera only translates (tool-velocity control keeps its orientation) and looks
straight down, so points of the table plane map between the goal image and the wrist image by a
similarity without rotation, p = c + sigma (q - c*) in pixels, with c the matched target centre in
the wrist image and c* its match in the goal image. sigma > 1: the scene looks larger than at the
goal (the camera is lower); at the goal sigma = 1 whatever the target's height.

Registration: both images are turned grey and downsampled; for every sigma on a log grid the goal
image's window around c* is resampled by sigma into the wrist image's frame and compared with the
wrist image around c by the NCC of ``cv2.TM_CCOEFF_NORMED`` (computed for all sigmas at once as one
matrix product, ``_best_ncc_over_shifts``) over shifts of up to ``shift_px``, which absorbs
the match's own error and the parallax of the target's height; the best sigma is refined by a
parabola through its neighbours' scores in log sigma. Lighting changes only gain and offset under
NCC; clutter that is not in the goal image lowers the score but covers little of the window.
"""

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch


@dataclass(frozen=True)
class GoalRegistration:
    """Registers wrist images on goal images by a scale about matched centres; see the module docstring.

    half_window_px: half side of the compared window in full-resolution px (clipped to the wrist
    image); downsample: factor applied to both images first; shift_px: search radius in
    downsampled px; log_span: the log sigma grid covers +-log_span (0.4: sigma 0.67-1.49, the
    realistic scenes' 0.69-1.43); steps_per_octave: grid steps per doubling of sigma;
    min_half_window_px: below this (full-resolution px, the target near the image border) no
    estimate is made (NaN); min_score: nor where the best NCC is below it (a wrong match, a flat
    window)."""

    half_window_px: int = 96
    downsample: int = 2
    shift_px: int = 2
    log_span: float = 0.4
    steps_per_octave: int = 16
    min_half_window_px: int = 24
    min_score: float = 0.3

    @property
    def log_scales(self) -> np.ndarray:
        step = math.log(2) / self.steps_per_octave
        count = int(self.log_span / step + 1e-9)
        return np.arange(-count, count + 1) * step

    def prepare(self, goal_images: torch.Tensor) -> list[np.ndarray]:
        """(B, H, W, 3) uint8 goal images -> their grey, downsampled float32 copies (once per episode)."""
        return [self._grey(image) for image in goal_images.cpu().numpy()]

    def log_scale(self, images: torch.Tensor, goals: list[np.ndarray], centres: torch.Tensor,
                  goal_centres: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """log sigma (B,) of each wrist image (B, H, W, 3) uint8 against its prepared goal, about the
        matched centres (B, 2) and goal centres (B, 2) in full-resolution px (x right, y down), and
        the registration's NCC score (B,); log sigma is NaN where the centre is lost or too near the
        border or the score is below ``min_score``."""
        results = [self._register_about(self._grey(image), goal, centre[None], goal_centre)
                   for image, goal, centre, goal_centre in zip(images.cpu().numpy(), goals, centres, goal_centres)]
        return tuple(torch.cat(parts) for parts in zip(*results)) if results else (torch.zeros(0), torch.zeros(0))

    def log_scale_about_places(self, image: torch.Tensor, goal: np.ndarray, centres: torch.Tensor,
                               goal_centre: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``log_scale`` of one wrist image (H, W, 3) uint8 against its prepared goal about each of K
        candidate centres (K, 2) px, with the one goal centre (2,) px: log sigma (K,) and score (K,).
        The image is turned grey once for all of them."""
        return self._register_about(self._grey(image.cpu().numpy()), goal, centres, goal_centre)

    def _register_about(self, grey: np.ndarray, goal: np.ndarray, centres: torch.Tensor,
                        goal_centre: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``_register`` of one grey image about each of the centres (K, 2) full-resolution px (NaN
        where a centre or the goal centre is not finite): (K,) log sigma, (K,) score, float32."""
        goal_centre = self._downsampled(goal_centre)
        log_sigma, score = np.full(len(centres), np.nan), np.full(len(centres), np.nan)
        for k, centre in enumerate(self._downsampled(centres)):
            if np.isfinite(centre).all() and np.isfinite(goal_centre).all():
                log_sigma[k], score[k] = self._register(grey, goal, centre, goal_centre)
        return torch.from_numpy(log_sigma).float(), torch.from_numpy(score).float()

    def _downsampled(self, px: torch.Tensor) -> np.ndarray:
        """Full-resolution pixel coordinates -> those of the downsampled images (float64)."""
        return (px.cpu().double().numpy() + 0.5) / self.downsample - 0.5

    def _grey(self, image: np.ndarray) -> np.ndarray:
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
        if self.downsample == 1:
            return grey
        return cv2.resize(grey, None, fx=1 / self.downsample, fy=1 / self.downsample, interpolation=cv2.INTER_AREA)

    def curve(self, image: torch.Tensor, goal: np.ndarray, centre: torch.Tensor,
              goal_centre: torch.Tensor) -> "RegistrationCurve | None":
        """What one registration compares, for pictures and checks: one wrist image (H, W, 3) uint8,
        its prepared goal, the matched centre (2,) and goal centre (2,) in full-resolution px. None
        where no window fits (a centre not finite or too near the border)."""
        centre, goal_centre = self._downsampled(centre[None])[0], self._downsampled(goal_centre[None])[0]
        if not (np.isfinite(centre).all() and np.isfinite(goal_centre).all()):
            return None
        return self._curve(self._grey(image.cpu().numpy()), goal, centre, goal_centre)

    def _curve(self, image: np.ndarray, goal: np.ndarray, centre: np.ndarray,
               goal_centre: np.ndarray) -> "RegistrationCurve | None":
        """The NCC of every sigma about the downsampled centres (``curve``'s result), None where the
        window would be under ``min_half_window_px``."""
        r = self.shift_px
        height, width = image.shape
        x, y = int(round(centre[0])), int(round(centre[1]))
        half = min(self.half_window_px // self.downsample, x - r, y - r, width - 1 - x - r, height - 1 - y - r)
        if half < self.min_half_window_px / self.downsample:
            return None
        region = image[y - half - r:y + half + r + 1, x - half - r:x + half + r + 1]
        side = 2 * half + 1
        windows = []
        for log_sigma in self.log_scales:
            inverse = math.exp(-log_sigma)
            # window pixel (u, v) <- goal pixel c* + ((u, v) - half) / sigma (centre at the rounded x, y)
            to_goal = np.array([[inverse, 0, goal_centre[0] - (half + centre[0] - x) * inverse],
                                [0, inverse, goal_centre[1] - (half + centre[1] - y) * inverse]], np.float32)
            windows.append(cv2.warpAffine(goal, to_goal, (side, side), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                          borderMode=cv2.BORDER_REFLECT))
        windows = np.stack(windows)
        return RegistrationCurve(self.log_scales, _best_ncc_over_shifts(region, windows), region[r:r + side, r:r + side], windows)

    def _register(self, image: np.ndarray, goal: np.ndarray, centre: np.ndarray,
                  goal_centre: np.ndarray) -> tuple[float, float]:
        curve = self._curve(image, goal, centre, goal_centre)
        if curve is None:
            return math.nan, math.nan
        scores, log_scales = curve.scores, curve.log_scales
        best = curve.best
        if not scores[best] >= self.min_score:
            return math.nan, float(scores[best])
        shift = 0.0
        if 0 < best < len(scores) - 1:
            curvature = scores[best - 1] - 2 * scores[best] + scores[best + 1]
            if curvature < 0:
                shift = float(np.clip(0.5 * (scores[best - 1] - scores[best + 1]) / curvature, -0.5, 0.5))
        return float(log_scales[best] + shift * (log_scales[1] - log_scales[0])), float(scores[best])


@dataclass(frozen=True)
class RegistrationCurve:
    """One registration's evidence, in the downsampled grey images (``GoalRegistration.downsample``).

    log_scales: (S,) the log sigma grid; scores: (S,) best NCC over the shifts at each; wrist_window:
    (n, n) the wrist image about the matched centre (unshifted); goal_windows: (S, n, n) the goal
    image about its centre resampled by each sigma into the wrist window's frame."""
    log_scales: np.ndarray
    scores: np.ndarray
    wrist_window: np.ndarray
    goal_windows: np.ndarray

    @property
    def best(self) -> int:
        """Index of the best-scoring sigma on the grid (before the parabola)."""
        return int(np.nan_to_num(self.scores, nan=-1.0).argmax())


def _best_ncc_over_shifts(region: np.ndarray, windows: np.ndarray) -> np.ndarray:
    """For each of the (S, n, n) ``windows``, the best ``cv2.TM_CCOEFF_NORMED`` score over every
    placement of it in ``region`` ((n + 2r, n + 2r), float32): (S,). The (2r + 1)^2 placements are few,
    so one matrix product of the centred windows with the centred placements does what S calls of
    ``cv2.matchTemplate`` would (each transforms the whole region): 12x faster for 19 windows of
    97 px, and closer to a float64 reference (5e-7 against 1.5e-5). Flat windows or placements score 0."""
    side = windows.shape[-1]
    placements = torch.from_numpy(region).unfold(0, side, 1).unfold(1, side, 1).reshape(-1, side * side)
    placements = placements - placements.mean(1, keepdim=True)
    flat = torch.from_numpy(windows).reshape(len(windows), -1)
    flat = flat - flat.mean(1, keepdim=True)
    products = flat @ placements.T  # (S, placements)
    norms = flat.norm(dim=1)[:, None] * placements.norm(dim=1)[None]
    scores = torch.where(norms > 0, products / norms.clamp_min(1e-12), 0.0)
    return scores.amax(1).double().numpy()
