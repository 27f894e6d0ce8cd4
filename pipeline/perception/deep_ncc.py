"""Deep-feature NCC template matcher (paper 3.1 and 4.1, after Kim et al. 2017).

F_temp = backbone(template) and F_map = backbone(image) (``backbones.FeatureExtractor``); the NCC
map (Eq. 1, ``ncc.ncc_map``) between F_temp and every window of F_map peaks at the match. The
peak is refined to sub-cell precision and mapped to input pixels: the template's feature grid
placed with its top-left cell on map cell (p, q) puts the template's pixel origin at image pixel
(q, p) * stride, hence its centre at x = q * stride + w/2, y = p * stride + h/2.

Scale-adaptive variant: ``scales`` resizes the template (bilinear, antialiased) to several sizes;
each is correlated with the same image features and the best-scoring scale wins. The layer is
chosen once, from the nominal template size. The servo task keeps the camera height, so the
default is the single scale 1.
"""

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from pipeline.perception.backbones import FeatureExtractor
from pipeline.perception.base import TemplateMatcher
from pipeline.perception.explanation import MatchExplanation, best_score_near, place_cell
from pipeline.perception.ncc import ncc_map, refined_peak


@dataclass
class TemplateFeatures:
    """Templates prepared once per episode: per scale, features (B, C, h', w') and size (h, w) in px."""
    features: list[torch.Tensor]
    sizes: list[tuple[int, int]]


class DeepNCCMatcher(TemplateMatcher):
    """NCC on CNN features; ``match_batch`` runs on ``device`` (CPU or CUDA) in inference mode."""

    def __init__(self, backbone: str | FeatureExtractor = "mobilenet_v2", template_side: int = 32,
                 depth: int | None = None, scales: tuple[float, ...] = (1.0,), device: str | torch.device = "cpu",
                 download: bool = False):
        """backbone: a torchvision name (see ``backbones.BACKBONES``) or a ready FeatureExtractor;
        template_side (px) and depth pick the layer (``FeatureExtractor.from_torchvision``);
        scales: template resize factors for the scale-adaptive variant."""
        if isinstance(backbone, str):
            backbone = FeatureExtractor.from_torchvision(backbone, template_side, depth, download=download)
        self.device = torch.device(device)
        self.extractor = backbone.to(self.device).to(memory_format=torch.channels_last)
        self.scales = tuple(scales)
        self.name = f"cnn_{backbone.name.split('[')[0]}"

    @torch.inference_mode()
    def prepare(self, templates: torch.Tensor) -> TemplateFeatures:
        """(B, h, w, 3) uint8 templates -> features of each resized template, computed once."""
        templates = templates.to(self.device)
        h, w = templates.shape[1:3]
        features, sizes = [], []
        for scale in self.scales:
            size = (max(1, round(h * scale)), max(1, round(w * scale)))
            resized = templates if size == (h, w) else F.interpolate(
                templates.permute(0, 3, 1, 2).float(), size=size, mode="bilinear", antialias=True,
                align_corners=False).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1)
            features.append(self.extractor(resized).contiguous())
            sizes.append(size)
        return TemplateFeatures(features, sizes)

    def template_shape(self, prepared: TemplateFeatures) -> tuple[int, int, int]:
        return (prepared.features[0].shape[0], *max(prepared.sizes))

    @torch.inference_mode()
    def ncc_maps(self, images: torch.Tensor, prepared: TemplateFeatures) -> list[torch.Tensor]:
        """One (B, H', W') NCC map in feature cells per template scale."""
        image_features = self.extractor(images.to(self.device)).contiguous()
        batch = image_features.shape[0]
        return [ncc_map(image_features, template if template.shape[0] == batch else template.expand(batch, -1, -1, -1))
                for template in prepared.features]

    def _peaks(self, maps: list[torch.Tensor], prepared: TemplateFeatures) -> torch.Tensor:
        """``ncc_maps``' maps -> (B, scales, 3) each scale's refined peak: x, y px of the template's centre, score."""
        stride = self.extractor.stride
        peaks = []
        for scores, (h, w) in zip(maps, prepared.sizes):
            row, col, peak = refined_peak(scores)
            peaks.append(torch.stack([col * stride + w / 2, row * stride + h / 2, peak], -1))
        return torch.stack(peaks, 1)

    @torch.inference_mode()
    def match_prepared(self, images: torch.Tensor, prepared: TemplateFeatures) -> torch.Tensor:
        peaks = self._peaks(self.ncc_maps(images, prepared), prepared)
        best = peaks[..., 2].argmax(1)
        return peaks[torch.arange(len(best), device=best.device), best].float()

    @torch.inference_mode()
    def explain(self, image, prepared: TemplateFeatures,
                target_px: tuple[float, float] | None = None) -> MatchExplanation:
        """Why ``image`` ((1, H, W, 3) uint8) matched where it did against one prepared template: the match, the
        layer's NCC at its cell, and the best score near the match and, given the true target's centre
        ``target_px`` (x, y px), near the target (``MatchExplanation``; sigma is the winning template scale, no
        parts, no look-alikes)."""
        images, prepared = self.checked_inputs(image, prepared)
        if len(images) != 1 or prepared.features[0].shape[0] != 1:
            raise ValueError(f"explain takes one image and one template, got {len(images)} and "
                             f"{prepared.features[0].shape[0]}")
        maps = self.ncc_maps(images, prepared)
        peaks = self._peaks(maps, prepared)[0]  # (scales, 3), as match_prepared picks from
        scale = int(peaks[:, 2].argmax())
        x, y, score = peaks[scale].float().tolist()
        maps = [scores[0] for scores in maps]
        stride = self.extractor.stride
        row, col = place_cell(x, y, stride, prepared.sizes[scale], 1.0, tuple(maps[scale].shape))
        first_grid_score = best_score_near(maps, prepared.sizes, stride, 1.0, (x, y))
        target_score = None if target_px is None else best_score_near(maps, prepared.sizes, stride, 1.0, target_px)
        return MatchExplanation((x, y, score, self.scales[scale]), scale, ("whole",),
                                {self.extractor.name: [float(maps[scale][row, col])]}, [], [], first_grid_score,
                                target_score)
