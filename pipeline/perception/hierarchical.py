"""Hierarchical, scale-adaptive deep-feature NCC matcher (the `scale`, `robust` and `photo` presets).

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
- **Parts** (``PARTS``). With ``"halves"`` each tap scores a place by the best NCC of the
  template's four halves (top, bottom, left, right), each its own template, so a target that is at
  least half visible still scores as itself where clutter or the image border hides the rest.
- **Fusion.** Each tap's NCC map is resampled (bilinear) onto the grid of the finest tap and the
  maps are averaged with the tap weights, so the fused score is still in [-1, 1].
- **Peak.** Per scale, the fused map's peak (parabolic sub-cell refinement) is the match at that
  scale; the best-scoring scale wins. Its sigma, refined by a parabola through the peak scores of
  that scale and its neighbours in log sigma, is the scale estimate: the target's size in the
  image divided by its size in the template (> 1: it looks larger than in the template).
- **Verification of ambiguous peaks.** Where the runner-up peak (another place at least
  ``Verification.separation_px`` away, any scale) scores above ``Verification.ambiguity`` times the
  best, the best ``Verification.candidates`` places are matched again on image crops around them at
  ``Verification.enlarge`` times the resolution (the template prepared at that resolution too), the
  peak kept within ``margin_px`` of each place; the best verified peak is the match. A finer grid
  separates look-alikes that the first grid blurs together, and only the ambiguous frames pay for it
  (docs/design.md, "Verification").
- **Look-alikes explained away** (``LookAlikes``, with ``prepare_in_context``). Objects that looked
  like the target where the template was taken (its picture's best places outside the template's
  own box) are cut out and prepared like the template; a place then scores its fused NCC less a
  fraction of the best look-alike's fused NCC there, so a place that one of them explains better
  than the template loses to the target.
- **Cascade** (``cascade``). The whole template's fused first pass (no parts, no look-alikes, no
  verification) runs first on the same feature maps; where its runner-up place scores at most
  ``cascade`` times its best, its match stands, and only the other frames pay for the parts, the
  look-alikes and the verification (docs/design.md, "Cascade").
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
from typing import NamedTuple

import torch
import torch.nn.functional as F

from pipeline.perception.backbones import MultiTapExtractor
from pipeline.perception.base import TemplateContext, TemplateMatcher, as_image_batch
from pipeline.perception.explanation import MatchExplanation, best_score_near, place_cell
from pipeline.perception.ncc import CENTRINGS, FeatureMapNCC, TemplateSpectra, refined_peak, stacked_maps
from pipeline.perception.threads import map_on_threads, one_thread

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


@dataclass(frozen=True)
class Verification:
    """When and how ambiguous peaks are matched again at a finer resolution (module docstring).

    candidates: places verified; ambiguity: verify when runner-up / best peak score exceeds this;
    enlarge: resolution factor over the first match's; margin_px: how far (caller's px) the
    verified peak may move from its place; context_px: image kept around each crop beyond the
    template and margin, so the deep taps see real surroundings; separation_px: distinct places
    are at least this far apart; centring: of every tap on the crops (``ncc.CENTRINGS``; ``"image"``
    centres by each crop's channel means: as accurate as ``"window"`` on 300 held-out frames and 3x
    cheaper, which computes a float64 summed-area table per channel of every tap)."""
    candidates: int = 3
    ambiguity: float = 0.8
    enlarge: float = 2.0
    margin_px: int = 8
    context_px: int = 16
    separation_px: float = 10.0
    centring: str = "image"


PARTS = ("whole", "halves")
"""What each tap correlates: ``"whole"``, the template; ``"halves"``, its top, bottom, left and right
halves, each with its own NCC (Eq. 1 or the centred cosine over the half), the best of the four
scoring the place. On the realistic scenes most misses are targets half hidden by a clutter object
seen in perspective (docs/design.md, "Halves")."""


PART_VERIFICATIONS = {"whole": Verification(), "halves": Verification(candidates=5)}
"""Each ``PARTS``' default verification of ambiguous peaks. The halves verify 5 places instead of 3:
half of another object scores near the target more often, and the target is then one of the 3rd
to 5th places (realistic 500 frames: 95.8 against 95.2 %, held-out 300: 96.0 against 95.7 %, no
frame lost; 8 places gained nothing more; for the whole template 5 places changed 3 of the 500
frames, 2 gained and 1 lost, so it keeps 3; docs/design.md, "Halves")."""


PART_NAMES = {"whole": ("whole",), "halves": ("top", "bottom", "left", "right")}
"""The parts ``template_parts`` returns, in its order, per ``PARTS``."""


def template_parts(features: torch.Tensor, parts: str) -> list[tuple[torch.Tensor, tuple[int, int]]]:
    """(B, C, h, w) template features (cells) -> the parts that ``parts`` names, each with its offset
    (rows, cols) in cells from the template's top-left cell. A side of one cell is not halved: such a
    template stays whole."""
    h, w = features.shape[-2:]
    if parts == "whole" or min(h, w) < 2:
        return [(features, (0, 0))]
    return [(features[..., :h // 2, :], (0, 0)), (features[..., h // 2:, :], (h // 2, 0)),
            (features[..., :w // 2], (0, 0)), (features[..., w // 2:], (0, w // 2))]


@dataclass(frozen=True)
class LookAlikes:
    """How look-alikes in the template's picture are explained away (module docstring).

    count: look-alikes cut from the picture, its template's best fused places outside the template's
    box (at least ``separation_px`` or a quarter of the template's shorter side apart), template-sized;
    weight: fraction of the best look-alike's fused NCC subtracted from the template's at every place;
    parts: what each look-alike correlates (``PARTS``; whole: a quarter of the halves' cost)."""
    count: int = 4
    weight: float = 0.5
    separation_px: float = 8.0
    parts: str = "whole"


LOOK_ALIKES = LookAlikes()
"""The ``_lookalikes`` matchers' setting. Held-out 300 realistic frames, halves: 96.0 % without, 97.7 %
with 4 look-alikes at weight 0.5 (0.3 and 0.75: 98.0 %; 8 at 0.5: 98.0 % at 1.6x the time); hncc
(whole): 90.0 and 95.7 % (docs/design.md, "Look-alikes explained away")."""


CASCADE = 0.7
"""The ``robust_cascade`` preset's ambiguity (``HierarchicalNCCMatcher``'s ``cascade``). About 60 % of realistic
frames stand on the whole template's pass; against halves + look-alikes it lost 0, 1 and 2 frames of
three sets of 300, 500 and 300 (97.7, 97.4, 97.3 %), where the verification's 0.8 lost 0, 6 and 6
(docs/design.md, "Cascade")."""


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
    features of the templates' parts (``PARTS``) at every scale, scale-major; cells: per used tap and
    scale, the whole template's (h, w) in cells; offsets: per used tap and scale, each part's offset
    in cells (``template_parts``)."""
    count: int
    template_hw: tuple[int, int]
    enlarge: float
    taps: tuple[int, ...]
    sizes: list[tuple[int, int]]
    spectra: list[TemplateSpectra] = field(repr=False)
    cells: list[list[tuple[int, int]]] = field(repr=False)
    offsets: list[list[list[tuple[int, int]]]] = field(repr=False)
    verifiers: list["PreparedTemplates"] = field(default_factory=list, repr=False)
    """Per template, itself prepared at the verification's resolution (empty: no verification)."""
    look_alikes: list["PreparedTemplates | None"] = field(default_factory=list, repr=False)
    """Per template, its look-alikes prepared alike (``LookAlikes``; None: none found; empty: no context)."""
    look_alike_boxes: list[torch.Tensor] = field(default_factory=list, repr=False)
    """Per template, (n, 4) float x, y, w, h of its look-alikes in its context picture, px (empty: no context)."""
    quick: "PreparedTemplates | None" = field(default=None, repr=False)
    """The templates prepared whole, for the cascade's first pass (None: no cascade)."""


class MatchPass(NamedTuple):
    """One pass that decides some images' matches (``HierarchicalNCCMatcher._stages``): its fused maps
    (one (B, H', W') per scale) and their stride (px), the templates as the pass prepared them, and (B,)
    bool the images it decides."""
    fused: list[torch.Tensor]
    stride: int
    prepared: PreparedTemplates
    decides: torch.Tensor


class HierarchicalNCCMatcher(TemplateMatcher):
    """Fused multi-depth NCC over template scales; see the module docstring. With one scale it makes
    no scale estimate (``estimates_scale`` False; sigma is 1)."""

    def __init__(self, backbone: str | MultiTapExtractor = "mobilenet_v2", weights: tuple[float, ...] | None = None,
                 centrings: tuple[str, ...] | None = None, scales: tuple[float, ...] = DEFAULT_SCALES,
                 min_template_side: int = 32, verification: Verification | None | str = "parts",
                 parts: str = "whole", look_alikes: LookAlikes | None = None, cascade: float | None = None,
                 device: str | torch.device = "cpu", download: bool = False):
        """backbone: a key of HIERARCHIES (its taps, weights, centrings) or a ready MultiTapExtractor;
        weights: fusion weight per tap (default: the hierarchy's, or equal); centrings: per tap,
        ``"window"`` (Eq. 1) or ``"image"`` (default: the hierarchy's, or all ``"window"``); scales:
        template resize factors; min_template_side: px below which templates and images are enlarged;
        verification: how ambiguous peaks are verified (None: never; ``"parts"``: the default of
        ``parts``, ``PART_VERIFICATIONS``); parts: what each tap correlates (``PARTS``); look_alikes:
        how ``prepare_in_context`` explains away look-alikes (None: it is ``prepare``); cascade: the
        ambiguity (runner-up / best place score of the whole template's first pass) up to which that pass's
        match stands (module docstring; None: every frame gets the parts and look-alikes; needs halves or
        look-alikes to escalate to)."""
        if isinstance(backbone, str):
            if backbone not in HIERARCHIES:
                raise ValueError(f"no tap hierarchy for {backbone!r}; choose from {sorted(HIERARCHIES)}")
            hierarchy = HIERARCHIES[backbone]
            backbone = MultiTapExtractor.from_torchvision(backbone, hierarchy.taps, download=download)
            weights, centrings = weights or hierarchy.weights, centrings or hierarchy.centrings
        weights = tuple(weights or (1.0,) * len(backbone.taps))
        centrings = tuple(centrings or ("window",) * len(backbone.taps))
        if len(weights) != len(backbone.taps) or min(weights) < 0 or sum(weights) <= 0:
            raise ValueError(f"need one non-negative weight per tap ({', '.join(t.module for t in backbone.taps)}), "
                             f"got {weights}")
        if len(centrings) != len(backbone.taps) or not set(centrings) <= set(CENTRINGS):
            raise ValueError(f"need one centring per tap ({', '.join(t.module for t in backbone.taps)}) from {CENTRINGS}, "
                             f"got {centrings}")
        self.centrings = centrings
        if parts not in PARTS:
            raise ValueError(f"parts must be one of {PARTS}, got {parts!r}")
        self.parts = parts
        if not scales or min(scales) <= 0:
            raise ValueError(f"scales must be positive template resize factors, got {scales}")
        self.device = torch.device(device)
        self.extractor = backbone.to(self.device).to(memory_format=torch.channels_last)
        self.weights = weights
        self.scales = tuple(sorted(scales))
        self.estimates_scale = len(self.scales) > 1
        self.min_template_side = min_template_side
        if verification == "parts":
            verification = PART_VERIFICATIONS[parts]
        if verification is not None and (verification.candidates < 2 or verification.enlarge <= 1):
            raise ValueError(f"verification needs >= 2 candidates and enlarge > 1, got {verification}")
        self.verification = verification
        if look_alikes is not None and (look_alikes.count < 1 or look_alikes.weight <= 0):
            raise ValueError(f"look_alikes needs count >= 1 and weight > 0, got {look_alikes}")
        if look_alikes is not None and look_alikes.parts not in PARTS:
            raise ValueError(f"look_alikes' parts must be one of {PARTS}, got {look_alikes.parts!r}")
        self.look_alikes = look_alikes
        if cascade is not None and not 0 < cascade < 1:
            raise ValueError(f"cascade is a runner-up / best score ratio in (0, 1), got {cascade}")
        if cascade is not None and parts == "whole" and look_alikes is None:
            raise ValueError("a cascade escalates to the template's halves or its look-alikes; this matcher has neither")
        self.cascade = cascade
        self.last_escalated: torch.Tensor | None = None
        """With a cascade: (B,) bool, the images of the last match call (``match_with_places``, which every
        match goes through) that its whole template's pass left to the second pass; None before the first
        call and without a cascade."""
        self.name = f"fused_{backbone.name.split('{')[0]}"

    @torch.inference_mode()
    def prepare(self, templates: torch.Tensor) -> PreparedTemplates:
        """(B, h, w, 3) uint8 templates -> per scale and tap, the features' spectra (kept per map size)."""
        templates = templates.to(self.device)
        enlarge = max(1.0, self.min_template_side / min(templates.shape[1:3]))
        prepared = self._prepared_at(templates, enlarge, self.centrings)
        if self.cascade is not None:
            prepared.quick = self._prepared_at(templates, enlarge, self.centrings, "whole")
        if self.verification is not None:
            centrings = (self.verification.centring,) * len(self.centrings)
            prepared.verifiers = [self._prepared_at(template[None], enlarge * self.verification.enlarge, centrings)
                                  for template in templates]
        return prepared

    @property
    def uses_context(self) -> bool:
        return self.look_alikes is not None

    @torch.inference_mode()
    def prepare_in_context(self, templates: torch.Tensor, context: TemplateContext) -> PreparedTemplates:
        """``prepare``, plus each template's look-alikes in ``context`` (``LookAlikes``), prepared at
        the first pass's resolution and, for the verification, at its own."""
        prepared = self.prepare(templates)
        if self.look_alikes is None:
            return prepared
        pictures = as_image_batch(context.images, "context images").to(self.device)
        if len(pictures) != prepared.count or tuple(context.boxes.shape) != (prepared.count, 4):
            raise ValueError(f"need one context picture and one (x, y, w, h) box per template ({prepared.count}), "
                             f"got {len(pictures)} pictures and boxes of shape {tuple(context.boxes.shape)}")
        crops, prepared.look_alike_boxes = self._look_alike_crops(pictures, context.boxes.to(self.device), prepared)
        parts = self.look_alikes.parts
        prepared.look_alikes = [self._prepared_at(c, prepared.enlarge, self.centrings, parts) if len(c) else None
                                for c in crops]
        if self.verification is not None:
            centrings = (self.verification.centring,) * len(self.centrings)
            for verifier, c in zip(prepared.verifiers, crops):
                verifier.look_alikes = [self._prepared_at(c, verifier.enlarge, centrings, parts) if len(c) else None]
        return prepared

    def _look_alike_crops(self, pictures: torch.Tensor, boxes: torch.Tensor,
                          prepared: PreparedTemplates) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Per template, (n, h, w, 3) uint8 crops of its picture, template-sized, centred on its best
        ``LookAlikes.count`` places outside its box (shifted inside the picture where they overhang),
        and their (n, 4) float boxes x, y, w, h in the picture's px."""
        look_alikes = self.look_alikes
        fused, stride = self.fused_maps(pictures, prepared)
        h, w = prepared.template_hw
        separation = max(look_alikes.separation_px, min(h, w) / 4)
        height, width = pictures.shape[1:3]
        crops, crop_boxes = [], []
        for picture, (bx, by, bw, bh), places in zip(pictures, boxes.tolist(),
                                                     self._places(fused, stride, prepared, 2 * look_alikes.count,
                                                                  separation)):
            centre_x, centre_y = bx + bw / 2, by + bh / 2
            outside = [(x, y) for x, y, _ in places if abs(x - centre_x) >= bw / 2 or abs(y - centre_y) >= bh / 2]
            corners = [(min(max(0, round(x - w / 2)), width - w), min(max(0, round(y - h / 2)), height - h))
                       for x, y in outside[:look_alikes.count]]
            crops.append(torch.stack([picture[y:y + h, x:x + w] for x, y in corners]) if corners
                         else picture.new_zeros(0, h, w, 3))
            crop_boxes.append(torch.tensor([(x, y, w, h) for x, y in corners], dtype=torch.float32).view(-1, 4))
        return crops, crop_boxes

    def _prepared_at(self, templates: torch.Tensor, enlarge: float, centrings: tuple[str, ...],
                     parts: str | None = None) -> PreparedTemplates:
        """``prepare`` with templates and images enlarged by ``enlarge``, the taps' ``centrings`` and
        ``parts`` (default: the matcher's), without verifiers."""
        h, w = templates.shape[1:3]
        sizes = [(max(1, round(h * enlarge * s)), max(1, round(w * enlarge * s))) for s in self.scales]
        smallest = min(min(size) for size in sizes)
        taps = tuple(k for k, (tap, weight) in enumerate(zip(self.extractor.taps, self.weights))
                     if weight > 0 and smallest / tap.stride >= MIN_TEMPLATE_CELLS)
        if not taps:
            taps = (min(range(len(self.extractor.taps)), key=lambda k: self.extractor.taps[k].stride),)
        per_tap = zip(*(self.extractor(resize_images(templates, size), taps) for size in sizes))  # [tap][scale]
        spectra, cells, offsets = [], [], []
        for k, features in zip(taps, per_tap):
            split = [template_parts(f, parts or self.parts) for f in features]  # [scale][part]
            spectra.append(TemplateSpectra([part for parts in split for part, _ in parts], centrings[k]))
            cells.append([tuple(f.shape[-2:]) for f in features])
            offsets.append([[offset for _, offset in parts] for parts in split])
        return PreparedTemplates(len(templates), (h, w), enlarge, taps, sizes, spectra, cells, offsets)

    def template_shape(self, prepared: PreparedTemplates) -> tuple[int, int, int]:
        return (prepared.count, *prepared.template_hw)

    @torch.inference_mode()
    def fused_maps(self, images: torch.Tensor, prepared: PreparedTemplates) -> tuple[list[torch.Tensor], int]:
        """One fused (B, H', W') NCC map per scale on the finest used tap's grid, and that grid's stride
        (px); with look-alikes prepared, less ``LookAlikes.weight`` x the best look-alike's map."""
        return self._fused_less_look_alikes(self._feature_maps(images, prepared), prepared)

    def _fused_less_look_alikes(self, maps: dict[int, FeatureMapNCC],
                                prepared: PreparedTemplates) -> tuple[list[torch.Tensor], int]:
        """``fused_maps`` of the images' feature maps ``maps`` (``_feature_maps``)."""
        fused, fine = self._fused(maps, prepared)
        if prepared.count == 1 and prepared.look_alikes and prepared.look_alikes[0] is not None:
            look_alikes = prepared.look_alikes[0]  # one template's look-alikes, each against every image at once
            theirs, _ = self._fused(maps, look_alikes, all_pairs=True)
            for scores, their_scores in zip(fused, theirs):
                scores -= self.look_alikes.weight * their_scores.view(look_alikes.count, *scores.shape).amax(0)
        elif prepared.count > 1:
            for b, look_alikes in enumerate(prepared.look_alikes):
                if look_alikes is not None:  # the look-alikes of image b's template, all at once against image b
                    theirs, _ = self._fused({k: m.select(b) for k, m in maps.items()}, look_alikes, all_pairs=True)
                    for scores, their_scores in zip(fused, theirs):
                        scores[b] -= self.look_alikes.weight * their_scores.amax(0)
        return fused, fine

    def _feature_maps(self, images: torch.Tensor, prepared: PreparedTemplates) -> dict[int, FeatureMapNCC]:
        """Per tap used by ``prepared``, the images' (enlarged by ``prepared.enlarge``) feature map, ready for NCC."""
        images = images.to(self.device)
        if prepared.enlarge > 1:
            images = resize_images(images, tuple(round(n * prepared.enlarge) for n in images.shape[1:3]))
        features = self.extractor(images, prepared.taps, planar=True)
        maps = map_on_threads(lambda tap: FeatureMapNCC(*tap), zip(features, (s.centring for s in prepared.spectra)))
        return dict(zip(prepared.taps, maps))

    def _fused(self, maps: dict[int, FeatureMapNCC], prepared: PreparedTemplates,
               all_pairs: bool = False) -> tuple[list[torch.Tensor], int]:
        """``fused_maps`` of the feature maps of every tap of ``prepared``, before the look-alikes
        (``all_pairs``: every template against every map, ``FeatureMapNCC.scores``)."""
        strides = [self.extractor.taps[k].stride for k in prepared.taps]
        fine = min(strides)
        weights = torch.tensor([self.weights[k] for k in prepared.taps])
        weights = (weights / weights.sum()).tolist()
        scores = map_on_threads(lambda tap: _best_part(maps[tap[0]].scores(tap[1], all_pairs), maps[tap[0]].size, *tap[2:]),
                                zip(prepared.taps, prepared.spectra, prepared.cells, prepared.offsets))  # [tap][scale]
        finest = strides.index(fine)
        fused = []
        with one_thread():
            for scale in range(len(prepared.sizes)):
                size = scores[finest][scale].shape[-2:]
                fused.append(sum(weight * _on_fine_grid(tap_scores[scale], stride // fine, size)
                                 for weight, tap_scores, stride in zip(weights, scores, strides)))
        return fused, fine

    def match_with_scale(self, images, templates) -> torch.Tensor:
        """Like ``match_batch``, plus the scale estimate: (B, 4) float32 (x, y, score, sigma), x, y in px."""
        return self.match_with_places(images, templates, 0)[0]

    @torch.inference_mode()
    def match_with_places(self, images, templates, count: int) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """``match_with_scale``'s (B, 4), and per image up to ``count`` distinct places of the same first
        grid, best first: (K, 3) x, y in px and the fused score (local maxima of every scale, at least
        ``Verification.separation_px`` apart; none for ``count`` 0). For a caller with other evidence of
        where the target is (``ServoStateWrapper``'s relocalisation); one pass serves both. With a cascade,
        each image's match and places come from the pass that decided it (``_stages``)."""
        images, prepared = self.checked_inputs(images, templates)
        matches = torch.empty(len(images), 4, device=self.device)
        places: list[torch.Tensor | None] = [None] * len(images)
        stages = self._stages(self._feature_maps(images, prepared), prepared)
        if self.cascade is not None:
            self.last_escalated = ~stages[0].decides
        for fused, stride, stage, decides in stages:
            stage_matches = self._best_of_scales(self._peaks(fused, stride, stage))
            if stage is prepared and self.verification is not None:
                for b, ambiguous in enumerate(self._ambiguous_places(fused, stride, prepared)):
                    if ambiguous is not None and decides[b]:  # one prepared template may serve every image
                        stage_matches[b] = self._verified(images[b], ambiguous,
                                                          prepared.verifiers[b if prepared.count > 1 else 0])
            matches[decides] = stage_matches[decides].float()
            if count:
                for b, kept in enumerate(self._places(fused, stride, stage, count, self._separation_px)):
                    if decides[b]:
                        places[b] = torch.tensor(kept, device=images.device)
        return matches.to(images.device), places if count else []

    @property
    def _separation_px(self) -> float:
        """How far apart (caller's px) distinct places are: the verification's ``separation_px`` or its default."""
        return (self.verification or Verification()).separation_px

    def _stages(self, maps: dict[int, FeatureMapNCC], prepared: PreparedTemplates) -> list[MatchPass]:
        """The passes that decide the images' matches (``MatchPass``). Without a cascade one pass, ``fused_maps``; with
        one, the whole template's, deciding the images where its runner-up place (the best at least
        ``Verification.separation_px`` from the best, among each scale's 4 best local maxima) scores at most
        ``cascade`` times its positive best, then, if any image is left, ``fused_maps`` for the others."""
        stages, stands = [], torch.zeros(next(iter(maps.values())).count, dtype=torch.bool, device=self.device)
        if prepared.quick is not None:
            quick, stride, stands = self._whole_template_pass(maps, prepared)
            stages.append(MatchPass(quick, stride, prepared.quick, stands))
        if not stands.all():
            stages.append(MatchPass(*self._fused_less_look_alikes(maps, prepared), prepared, ~stands))
        return stages

    def _whole_template_pass(self, maps: dict[int, FeatureMapNCC],
                             prepared: PreparedTemplates) -> tuple[list[torch.Tensor], int, torch.Tensor]:
        """The cascade's first pass (``_stages``): the whole template's fused maps, their stride and (B,) bool
        whether each image's match stands on them."""
        quick, stride = self._fused_less_look_alikes(maps, prepared.quick)
        stands = torch.tensor([kept[0][2] > 0 and (len(kept) < 2 or kept[1][2] <= self.cascade * kept[0][2])
                               for kept in self._places(quick, stride, prepared.quick, 2, self._separation_px)],
                              dtype=torch.bool, device=self.device)
        return quick, stride, stands

    @torch.inference_mode()
    def stands(self, images, templates) -> torch.Tensor:
        """(B,) bool: whether the whole template's pass decides each image's match (``cascade``); all False
        without a cascade. One more first pass of the images: for benchmarks, not the servo loop."""
        images, prepared = self.checked_inputs(images, templates)
        if prepared.quick is None:
            return torch.zeros(len(images), dtype=torch.bool)
        return self._whole_template_pass(self._feature_maps(images, prepared), prepared)[2].cpu()

    @one_thread()
    def _peaks(self, fused: list[torch.Tensor], stride: int, prepared: PreparedTemplates) -> torch.Tensor:
        """Each scale's refined peak in the caller's px: (B, scales, 3) x, y, score."""
        stacked, rows, cols = stacked_maps(fused)
        batch, scales = stacked.shape[:2]
        row, col, peak = refined_peak(stacked.flatten(0, 1), (rows.repeat(batch), cols.repeat(batch)))
        x, y = _centre_px(row.view(batch, scales), col.view(batch, scales), stride, _sides(prepared, rows.device),
                          prepared.enlarge)
        return torch.stack([x, y, peak.view(batch, scales)], -1)

    def _best_of_scales(self, peaks: torch.Tensor) -> torch.Tensor:
        """(B, scales, 3) per-scale peaks -> (B, 4) x, y, score of the best scale and the refined sigma."""
        best = peaks[..., 2].argmax(1)
        index = torch.arange(len(best), device=best.device)
        log_scale = torch.tensor(self.scales, device=best.device).log()
        sigma = _refined_scale(peaks[..., 2], best, log_scale).exp()
        return torch.cat([peaks[index, best], sigma[:, None]], -1)

    @one_thread()
    def _places(self, fused: list[torch.Tensor], stride: int, prepared: PreparedTemplates, count: int,
                separation_px: float) -> list[list[tuple[float, float, float]]]:
        """Per image, up to ``count`` places (x, y in the caller's px, fused score), best first, each a
        local maximum of some scale's fused map and at least ``separation_px`` from the others."""
        stacked, _, _ = stacked_maps(fused)  # (B, scales, H, W)
        # local maxima of every scale: 2 x 2 cell maxima that top their 3 x 3 neighbours (a 5 x 5
        # max-pool on the full grid costs 4x more)
        pooled, cells = F.max_pool2d(stacked, 2, 2, ceil_mode=True, return_indices=True)
        local = torch.where(pooled == F.max_pool2d(pooled, 3, 1, 1), pooled, -math.inf).flatten(2)
        top = local.topk(min(2 * count, local.shape[2]), dim=2)
        cell = cells.flatten(2).gather(2, top.indices)  # flat index on the fine grid, (B, scales, 2K)
        width = stacked.shape[-1]
        h, w = (side[:, None] for side in _sides(prepared, stacked.device))
        found = torch.stack([*_centre_px(cell // width, cell % width, stride, (h, w), prepared.enlarge), top.values],
                            -1).flatten(1, 2)  # (B, scales * 2K, 3)
        found = found.gather(1, found[..., 2].argsort(1, descending=True)[..., None].expand_as(found))
        places = []
        for peaks in found.tolist():  # greedy: best first, each new place >= separation_px from the kept ones
            kept = peaks[:1]
            for x, y, score in peaks[1:]:
                if len(kept) == count or not math.isfinite(score):
                    break
                if all(math.hypot(x - kx, y - ky) >= separation_px for kx, ky, _ in kept):
                    kept.append((x, y, score))
            places.append(kept)
        return places

    def _ambiguous_places(self, fused: list[torch.Tensor], stride: int,
                          prepared: PreparedTemplates) -> list[torch.Tensor | None]:
        """Per image, the best ``candidates`` distinct places (K, 2) x, y in the caller's px if its
        runner-up peak is ambiguous (``Verification.ambiguity``), else None."""
        verification = self.verification
        places = []
        for kept in self._places(fused, stride, prepared, verification.candidates, verification.separation_px):
            ambiguous = len(kept) > 1 and kept[0][2] > 0 and kept[1][2] > verification.ambiguity * kept[0][2]
            places.append(torch.tensor([k[:2] for k in kept], device=fused[0].device) if ambiguous else None)
        return places

    def _verified(self, image: torch.Tensor, places: torch.Tensor, prepared: PreparedTemplates) -> torch.Tensor:
        """The best peak within ``margin_px`` of one of ``places`` (K, 2) px (of its crop's centre, the
        place rounded to the coarsest tap's grid: within 2 px at enlarge 2), matched on crops of
        ``image`` (H, W, 3) with ``prepared`` (one template at the finer resolution): (4,) as
        ``_best_of_scales``, in the image's px."""
        verification = self.verification
        h, w = prepared.template_hw
        half = math.ceil(max(h, w) * max(self.scales) / 2) + verification.margin_px + verification.context_px
        padded = F.pad(image.permute(2, 0, 1)[None].float(), (half,) * 4, mode="replicate")[0].to(torch.uint8)
        # crop k covers image px corners[k] -+ half. Its first pixel sits on the enlarged image's grid of
        # the coarsest tap, so its cells are those of a pass over the whole enlarged image: a strided
        # network is not shift invariant, and off that grid an exact copy of the template scored 0.61
        # instead of 0.76 (a 1 px shift) and its peak moved by 0.5-1.3 px.
        step = max(1, round(max(self.extractor.taps[k].stride for k in prepared.taps) / prepared.enlarge))
        corners = (((places - half) / step).round() * step + half).long()
        crops = torch.stack([padded[:, y:y + 2 * half, x:x + 2 * half] for x, y in corners.tolist()]).permute(0, 2, 3, 1)
        fused, stride = self.fused_maps(crops, prepared)
        peaks = []
        for scores, (th, tw) in zip(fused, prepared.sizes):
            # the cells whose template centre lies within the margin of the crop's centre: centre (px) =
            # (cell * stride + side / 2) / enlarge, so cell = ((half +- margin) * enlarge - side / 2) / stride
            window = [slice(max(0, math.ceil(((half - verification.margin_px) * prepared.enlarge - side / 2) / stride)),
                            math.floor(((half + verification.margin_px) * prepared.enlarge - side / 2) / stride) + 1)
                      for side in (th, tw)]
            row, col, peak = refined_peak(scores[:, window[0], window[1]].contiguous())
            x, y = _centre_px(row + window[0].start, col + window[1].start, stride, (th, tw), prepared.enlarge)
            peaks.append(torch.stack([x + corners[:, 0] - half, y + corners[:, 1] - half, peak], -1).float())
        verified = self._best_of_scales(torch.stack(peaks, 1))
        best = verified[:, 2].argmax()
        height, width = image.shape[:2]
        verified[best, 0].clamp_(0, width)
        verified[best, 1].clamp_(0, height)
        return verified[best]

    @torch.inference_mode()
    def explain(self, image, prepared: PreparedTemplates,
                target_px: tuple[float, float] | None = None) -> MatchExplanation:
        """Why ``image`` ((1, H, W, 3) uint8) matched where it did against one prepared template: the match,
        each part's NCC per tap, each look-alike's fused NCC at its place, and the best first-grid score near
        the match and, given the true target's centre ``target_px`` (x, y px), near the target
        (``MatchExplanation``), all from the pass that decided the match (with a cascade: the whole
        template's where its match stood). Costs about three matches: for pictures and debugging, not the
        servo loop."""
        images, prepared = self.checked_inputs(image, prepared)
        if len(images) != 1 or prepared.count != 1:
            raise ValueError(f"explain takes one image and one template, got {len(images)} and {prepared.count}")
        match = self.match_with_scale(images, prepared)[0]
        x, y, _, sigma = match.tolist()
        scale = min(range(len(self.scales)), key=lambda i: abs(math.log(self.scales[i] / sigma)))
        size = prepared.sizes[scale]
        maps = self._feature_maps(images, prepared)
        fused, fine, stage, _ = next(passed for passed in self._stages(maps, prepared) if passed.decides[0])
        part_scores = {}
        for k, spectra, cells, offsets in zip(stage.taps, stage.spectra, stage.cells, stage.offsets):
            scores = maps[k].scores(spectra)  # scale-major, each scale's parts in turn
            first = sum(len(scale_offsets) for scale_offsets in offsets[:scale])
            valid = tuple(n - c + 1 for n, c in zip(maps[k].size, cells[scale]))
            row, col = place_cell(x, y, self.extractor.taps[k].stride, size, stage.enlarge, valid)
            part_scores[self.extractor.taps[k].module] = [float(scores[first + j][0, row + di, col + dj])
                                                          for j, (di, dj) in enumerate(offsets[scale])]
        names = PART_NAMES[self.parts] if len(stage.offsets[0][scale]) > 1 else PART_NAMES["whole"]
        look_alike_scores = []
        if stage.look_alikes and stage.look_alikes[0] is not None:
            theirs, _ = self._fused(maps, stage.look_alikes[0], all_pairs=True)
            row, col = place_cell(x, y, fine, size, stage.enlarge, tuple(theirs[scale].shape[-2:]))
            look_alike_scores = theirs[scale][:, row, col].tolist()
        boxes = stage.look_alike_boxes[0].tolist() if stage.look_alike_boxes else []
        fused = [scores[0] for scores in fused]
        first_grid_score = best_score_near(fused, stage.sizes, fine, stage.enlarge, (x, y))
        target_score = None if target_px is None else best_score_near(fused, stage.sizes, fine, stage.enlarge,
                                                                      target_px)
        escalated = None if prepared.quick is None else stage is prepared
        return MatchExplanation(tuple(match.tolist()), scale, names, part_scores, boxes, look_alike_scores,
                                first_grid_score, target_score, escalated)

    def match_prepared(self, images: torch.Tensor, prepared: PreparedTemplates) -> torch.Tensor:
        return self.match_with_scale(images, prepared)[:, :3]


SINGLE_LAYER_VERIFICATION = Verification(centring="window")
"""How the ``paper_verified`` preset (the paper's one layer as a one-tap fused matcher) verifies: the
defaults, with Eq. 1's window means on the crops as in the layer's first pass (300 held-out default
frames: 95.0 % against 94.7 % with the crops' means)."""


def _centre_px(row: torch.Tensor, col: torch.Tensor, stride: int, size: tuple,
               enlarge: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Caller's px (x, y) of the centre of a (h, w) = ``size`` template (ints, or tensors that broadcast
    with row and col) whose top-left corner lies on fine-grid cell (row, col) (stride px per cell) of an
    image enlarged by ``enlarge``."""
    return (col * stride + size[1] / 2) / enlarge, (row * stride + size[0] / 2) / enlarge


def _sides(prepared: PreparedTemplates, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The scaled templates' heights and widths (scales,), enlarged px (``PreparedTemplates.sizes``)."""
    return torch.tensor(prepared.sizes, device=device).unbind(1)


@one_thread()
def _best_part(part_scores: list[torch.Tensor], map_size: tuple[int, int], cells: list[tuple[int, int]],
               offsets: list[list[tuple[int, int]]]) -> list[torch.Tensor]:
    """Per scale, the best part's score at every place of the whole template, (B, H - h + 1, W - w + 1)
    on a (H, W) map: ``part_scores`` lists each scale's parts in turn, each map indexed by the part's own
    top-left cell, so the part at offset (di, dj) scores the template's place (p, q) at (p + di, q + dj)."""
    maps, best = iter(part_scores), []
    for (h, w), scale_offsets in zip(cells, offsets):
        parts = [next(maps) for _ in scale_offsets]
        if len(parts) == 1:
            best.append(parts[0])
            continue
        rows, cols = map_size[0] - h + 1, map_size[1] - w + 1
        best.append(torch.stack([scores[:, di:di + rows, dj:dj + cols]
                                 for scores, (di, dj) in zip(parts, scale_offsets)]).amax(0))
    return best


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
