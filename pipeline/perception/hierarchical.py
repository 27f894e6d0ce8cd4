"""Hierarchical, scale-adaptive deep-feature NCC matcher (issue 11).

In the spirit of Deep-DIM (Gao and Spratling 2021, whose best VGG features fuse a first-block layer
with fourth-block layers): NCC (Eq. 1) is computed on several depths of one backbone and fused.

- **Taps.** One forward pass of the image through the backbone gives a feature map per tap used
  (``backbones.MultiTapExtractor``, which stops after the deepest one); each map's FFT and
  summed-area tables are computed once per image (``ncc.FeatureMapNCC``) and shared by every
  template scale.
- **Scales.** At ``prepare`` (once per episode) the template is resized by each factor sigma of
  ``scales`` (bilinear, antialiased) and passed through the same taps; its spectra are kept per map
  size, stacked over the scales (``ncc.TemplateSpectra``), so a step costs one image forward pass
  plus, per tap, one channel-summed product of spectra and one batched inverse FFT for all scales.
- **Centring.** The shallow tap uses Eq. 1 (each window's channel means removed); deeper taps
  remove the image's channel means instead (``ncc.CENTRINGS``), which keeps how strongly each
  feature is present in a window - for deep features that is most of what they say.
- **Fusion.** Each tap's NCC map is resampled (bilinear) onto the grid of the finest tap and the
  maps are averaged with the tap weights, so the fused score is still in [-1, 1].
- **Peak.** Per scale, the fused map's peak (parabolic sub-cell refinement) is the match at that
  scale; the best-scoring scale wins. Its sigma, refined by a parabola through the peak scores of
  that scale and its neighbours in log sigma, is the scale estimate: the target's size in the
  image divided by its size in the template (> 1: it looks larger than in the template).
- **Small templates.** A tap is used only if the smallest scaled template spans at least
  ``MIN_TEMPLATE_CELLS`` of its cells on its shorter side (otherwise its NCC compares a cell or
  two); if no tap qualifies the finest one is used. A template whose shorter side is below
  ``min_template_side`` px is enlarged to it, and every image by the same factor, so its match is
  computed on a finer grid; results are mapped back to the caller's pixels.

Pixels follow ``base``: the template placed with its top-left corner on cell (p, q) of the fine
grid (stride s px) has its centre at x = q * s + w / 2, y = p * s + h / 2 in the (enlarged) image.
"""

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from pipeline.perception.backbones import MultiTapExtractor
from pipeline.perception.base import TemplateMatcher
from pipeline.perception.ncc import CENTRINGS, FeatureMapNCC, TemplateSpectra, refined_peak

MIN_TEMPLATE_CELLS = 3


@dataclass(frozen=True)
class Hierarchy:
    """A backbone's taps (module names inside its ``features``), their fusion weights and each
    tap's channel centring (``ncc.CENTRINGS``)."""
    taps: tuple[str, ...]
    weights: tuple[float, ...]
    centrings: tuple[str, ...]


HIERARCHIES = {
    # block 1's output (16 channels, RF 7 px, stride 2) with Eq. 1's window means; block 4's and
    # block 7's ReLU6 expansions (RF 19 / 59 px, stride 4 / 8) centred by the image's channel means,
    # weighted 2. The deep taps and weights were measured on the KTM real pairs; block 1 replaced
    # the stem (RF 3, 32 channels) on the realistic scenes: 88.4 against 86.8 % of 500 frames,
    # smallest targets 85.6 against 77.6 %, KTM AUC unchanged (docs/design.md, Matcher).
    "mobilenet_v2": Hierarchy(taps=("1", "4.conv.0", "7.conv.0"), weights=(1.0, 2.0, 2.0),
                              centrings=("window", "image", "image")),
    # Deep-DIM's choice translated to VGG-16: conv1_2, conv4_1 and conv4_2 (after their ReLUs). Untested
    # here: its weights cannot be had on this machine.
    "vgg16": Hierarchy(taps=("3", "18", "20"), weights=(1.0, 2.0, 2.0), centrings=("window", "image", "image")),
}

DEFAULT_SCALES = tuple(round(2 ** (k / 4), 4) for k in range(-2, 3))
"""0.71, 0.84, 1, 1.19, 1.41: the realistic scenes' 0.7-1.4x in steps of 2^(1/4)."""


def resize_images(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> uint8 (B, *size, 3), bilinear with antialiasing when shrinking."""
    if tuple(images.shape[1:3]) == tuple(size):
        return images
    resized = F.interpolate(images.permute(0, 3, 1, 2).float(), size=size, mode="bilinear", antialias=True,
                            align_corners=False)
    return resized.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1)


@dataclass
class PreparedTemplates:
    """Templates prepared once per episode.

    enlarge: factor applied to templates and images (1: none); taps: indices of the taps used;
    sizes: per scale, the scaled template's (h, w) in enlarged pixels; spectra: per used tap, the
    features of the templates at every scale."""
    count: int
    template_hw: tuple[int, int]
    enlarge: float
    taps: tuple[int, ...]
    sizes: list[tuple[int, int]]
    spectra: list[TemplateSpectra] = field(repr=False)


class HierarchicalNCCMatcher(TemplateMatcher):
    """Fused multi-depth NCC over template scales; see the module docstring."""

    estimates_scale = True

    def __init__(self, backbone: str | MultiTapExtractor = "mobilenet_v2", weights: tuple[float, ...] | None = None,
                 centrings: tuple[str, ...] | None = None, scales: tuple[float, ...] = DEFAULT_SCALES,
                 min_template_side: int = 32, device: str | torch.device = "cpu", download: bool = False):
        """backbone: a key of HIERARCHIES (its taps, weights, centrings) or a ready MultiTapExtractor;
        weights: fusion weight per tap (default: the hierarchy's, or equal); centrings: per tap,
        ``"window"`` (Eq. 1) or ``"image"`` (default: the hierarchy's, or all ``"window"``); scales:
        template resize factors; min_template_side: px below which templates and images are enlarged."""
        if isinstance(backbone, str):
            if backbone not in HIERARCHIES:
                raise ValueError(f"no tap hierarchy for {backbone!r}; choose from {sorted(HIERARCHIES)}")
            hierarchy = HIERARCHIES[backbone]
            backbone = MultiTapExtractor.from_torchvision(backbone, hierarchy.taps, download=download)
            weights, centrings = weights or hierarchy.weights, centrings or hierarchy.centrings
        weights = tuple(weights or (1.0,) * len(backbone.taps))
        centrings = tuple(centrings or ("window",) * len(backbone.taps))
        if len(weights) != len(backbone.taps) or min(weights) < 0 or sum(weights) <= 0:
            raise ValueError(f"need one non-negative weight per tap ({len(backbone.taps)}), got {weights}")
        if len(centrings) != len(backbone.taps) or not set(centrings) <= set(CENTRINGS):
            raise ValueError(f"need one centring per tap ({len(backbone.taps)}) from {CENTRINGS}, got {centrings}")
        self.centrings = centrings
        if not scales or min(scales) <= 0:
            raise ValueError(f"scales must be positive template resize factors, got {scales}")
        self.device = torch.device(device)
        self.extractor = backbone.to(self.device).to(memory_format=torch.channels_last)
        self.weights = weights
        self.scales = tuple(sorted(scales))
        self.min_template_side = min_template_side
        self.name = f"hncc_{backbone.name.split('{')[0]}"

    @torch.inference_mode()
    def prepare(self, templates: torch.Tensor) -> PreparedTemplates:
        """(B, h, w, 3) uint8 templates -> per scale and tap, the features' spectra (kept per map size)."""
        templates = templates.to(self.device)
        h, w = templates.shape[1:3]
        enlarge = max(1.0, self.min_template_side / min(h, w))
        sizes = [(max(1, round(h * enlarge * s)), max(1, round(w * enlarge * s))) for s in self.scales]
        smallest = min(min(size) for size in sizes)
        taps = tuple(k for k, (tap, weight) in enumerate(zip(self.extractor.taps, self.weights))
                     if weight > 0 and smallest / tap.stride >= MIN_TEMPLATE_CELLS)
        if not taps:
            taps = (min(range(len(self.extractor.taps)), key=lambda k: self.extractor.taps[k].stride),)
        per_tap = zip(*(self.extractor(resize_images(templates, size), taps) for size in sizes))  # [tap][scale]
        spectra = [TemplateSpectra(features, self.centrings[k]) for k, features in zip(taps, per_tap)]
        return PreparedTemplates(len(templates), (h, w), enlarge, taps, sizes, spectra)

    def template_shape(self, prepared: PreparedTemplates) -> tuple[int, int, int]:
        return (prepared.count, *prepared.template_hw)

    @torch.inference_mode()
    def fused_maps(self, images: torch.Tensor, prepared: PreparedTemplates) -> tuple[list[torch.Tensor], int]:
        """One fused (B, H', W') NCC map per scale on the finest used tap's grid, and that grid's stride (px)."""
        images = images.to(self.device)
        if prepared.enlarge > 1:
            images = resize_images(images, tuple(round(n * prepared.enlarge) for n in images.shape[1:3]))
        features = self.extractor(images, prepared.taps)
        maps = {k: FeatureMapNCC(f, self.centrings[k]) for k, f in zip(prepared.taps, features)}
        strides = [self.extractor.taps[k].stride for k in prepared.taps]
        fine = min(strides)
        weights = torch.tensor([self.weights[k] for k in prepared.taps])
        weights = (weights / weights.sum()).tolist()
        scores = [maps[k].scores(spectra) for k, spectra in zip(prepared.taps, prepared.spectra)]  # [tap][scale]
        finest = strides.index(fine)
        fused = []
        for scale in range(len(prepared.sizes)):
            size = scores[finest][scale].shape[-2:]
            fused.append(sum(weight * _on_fine_grid(tap_scores[scale], stride // fine, size)
                             for weight, tap_scores, stride in zip(weights, scores, strides)))
        return fused, fine

    @torch.inference_mode()
    def match_with_scale(self, images, templates) -> torch.Tensor:
        """Like ``match_batch``, plus the scale estimate: (B, 4) float32 (x, y, score, sigma), x, y in px."""
        images, prepared = self.checked_inputs(images, templates)
        fused, stride = self.fused_maps(images, prepared)
        candidates = []
        for scores, (h, w) in zip(fused, prepared.sizes):
            row, col, peak = refined_peak(scores)
            candidates.append(torch.stack([(col * stride + w / 2) / prepared.enlarge,
                                           (row * stride + h / 2) / prepared.enlarge, peak], -1))
        candidates = torch.stack(candidates, 1)  # (B, scales, 3)
        best = candidates[..., 2].argmax(1)
        index = torch.arange(len(best), device=best.device)
        log_scale = torch.tensor(self.scales, device=best.device).log()
        sigma = _refined_scale(candidates[..., 2], best, log_scale).exp()
        return torch.cat([candidates[index, best], sigma[:, None]], -1).float().to(images.device)

    def match_prepared(self, images: torch.Tensor, prepared: PreparedTemplates) -> torch.Tensor:
        return self.match_with_scale(images, prepared)[:, :3]


def _on_fine_grid(scores: torch.Tensor, factor: int, size: tuple[int, int]) -> torch.Tensor:
    """(B, H, W) scores on a grid ``factor`` times coarser than the fine one -> (B, *size) on the fine
    grid: coarse cell i lands on fine cell i * factor, bilinear in between; fine cells past the last
    coarse one repeat its row or column."""
    if factor > 1:
        height, width = scores.shape[-2:]
        scores = F.interpolate(scores[:, None], size=((height - 1) * factor + 1, (width - 1) * factor + 1),
                               mode="bilinear", align_corners=True)[:, 0]
    scores = scores[..., :size[0], :size[1]]
    return F.pad(scores[:, None], (0, size[1] - scores.shape[-1], 0, size[0] - scores.shape[-2]),
                 mode="replicate")[:, 0]


def _refined_scale(peaks: torch.Tensor, best: torch.Tensor, log_scale: torch.Tensor) -> torch.Tensor:
    """log sigma (B,) of the best scale, moved by a parabola through the peak scores (B, S) of it and
    its neighbours (uniform steps in log sigma assumed, at most half a step); ends stay put."""
    if len(log_scale) < 3:
        return log_scale[best]
    index = torch.arange(len(best), device=best.device)
    before = peaks[index, (best - 1).clamp(min=0)]
    after = peaks[index, (best + 1).clamp(max=len(log_scale) - 1)]
    peak = peaks[index, best]
    curvature = before - 2 * peak + after
    shift = torch.where(curvature < 0, 0.5 * (before - after) / curvature.clamp(max=-1e-12), 0.0).clamp(-0.5, 0.5)
    inside = (best > 0) & (best < len(log_scale) - 1)
    step = (log_scale[-1] - log_scale[0]) / (len(log_scale) - 1)
    return log_scale[best] + torch.where(inside, shift, 0.0) * step
