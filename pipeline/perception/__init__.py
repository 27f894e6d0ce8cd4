"""Perception: locate the episode's template in the wrist image (paper 3.1, 4.1).

Every matcher offers ``match(image, template) -> (x, y, score)`` in pixels of ``image`` and the
batched ``match_batch(images, templates) -> (B, 3)`` tensor; see ``base`` for the conventions.
``make_matcher(config)`` builds one from a ``MatcherConfig`` or a preset's name (``config.PRESETS``:
``paper``, the paper's deep-feature NCC on one layer; ``scale``, ``robust``, ... ; the baselines
``pixel_ncc``, ``sift``, ``orb``). ``make_matcher()`` is the paper's matcher.
"""

import torch

from pipeline.perception.base import TemplateMatcher
from pipeline.perception.backbones import BACKBONES, MultiTapExtractor
from pipeline.perception.classical import KeypointMatcher, PixelNCCMatcher
from pipeline.perception.config import PRESET_NAMES, PRESETS, MatcherConfig, MatcherPreset, matcher_config
from pipeline.perception.deep_ncc import DeepNCCMatcher
from pipeline.perception.hierarchical import HierarchicalNCCMatcher
from pipeline.perception.weights import require_checkpoint

DEFAULT_MATCHER = "paper"


def make_matcher(matcher: MatcherConfig | str = DEFAULT_MATCHER, device: str | torch.device = "cpu",
                 download: bool = False) -> TemplateMatcher:
    """The matcher ``matcher`` describes (a configuration or a preset's name), its CNN on ``device``.
    Weights come from torchvision's cache; a missing file raises ``weights.MissingWeightsError`` at
    once, naming it (``download=True`` lets torchvision fetch it)."""
    config = matcher_config(matcher)
    if config.method in ("sift", "orb"):
        matcher = KeypointMatcher(config.method)
    elif config.method == "pixel_ncc":
        matcher = PixelNCCMatcher()
    elif config.method == "single_layer":
        matcher = DeepNCCMatcher(config.backbone, scales=config.scales, device=device, download=download)
    else:
        extractor = MultiTapExtractor.from_torchvision(config.backbone, config.taps, download=download)
        matcher = HierarchicalNCCMatcher(extractor, weights=config.tap_weights, centrings=config.tap_centrings,
                                         scales=config.scales, verification=config.verification, parts=config.parts,
                                         look_alikes=config.look_alikes, cascade=config.cascade, device=device)
    matcher.name, matcher.config = config.name, config
    return matcher


__all__ = ["DEFAULT_MATCHER", "PRESETS", "PRESET_NAMES", "DeepNCCMatcher", "HierarchicalNCCMatcher", "KeypointMatcher",
           "MatcherConfig", "MatcherPreset", "PixelNCCMatcher", "TemplateMatcher", "make_matcher", "matcher_config"]


def check_weights(matcher: MatcherConfig | str = DEFAULT_MATCHER) -> None:
    """Raise ``weights.MissingWeightsError`` (or its ``CorruptWeightsError``) at once if the CNN
    weights ``matcher`` needs are absent or damaged; builds nothing (a command checks before it writes)."""
    config = matcher_config(matcher)
    if config.method not in ("sift", "orb", "pixel_ncc"):
        require_checkpoint(BACKBONES[config.backbone].weights)
