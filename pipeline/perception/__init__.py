"""Perception: locate the episode's template in the wrist image (paper 3.1, 4.1).

Every matcher offers ``match(image, template) -> (x, y, score)`` in pixels of ``image`` and the
batched ``match_batch(images, templates) -> (B, 3)`` tensor; see ``base`` for the conventions.
``make_matcher(name)`` builds one by name: ``cnn_<backbone>`` (deep-feature NCC, the paper's
method, one layer), ``cnn_<backbone>_verified`` (the same, ambiguous peaks matched again at twice
the resolution), ``hncc_<backbone>`` (hierarchical: NCC fused over several depths and searched
over template scales, with a scale estimate), ``hncc_<backbone>_halves`` (the same, each depth scoring
the best of the template's four halves, for partly hidden targets), either with ``_lookalikes`` (objects
that looked like the target in the template's picture explained away, ``LookAlikes``),
``hncc_<backbone>_halves_lookalikes_cascade`` (the same, where the whole template's first pass decides
the unambiguous frames alone, ``CASCADE``) or a baseline ``sift``, ``orb``, ``pixel_ncc``.
"""

from typing import Literal

from pipeline.perception.backbones import BACKBONES
from pipeline.perception.base import TemplateMatcher
from pipeline.perception.classical import KeypointMatcher, PixelNCCMatcher
from pipeline.perception.deep_ncc import DeepNCCMatcher
from pipeline.perception.hierarchical import (CASCADE, HIERARCHIES, LOOK_ALIKES, PART_VERIFICATIONS, SINGLE_LAYER_VERIFICATION,
                                               VERIFIED_BACKBONES, HierarchicalNCCMatcher, verified_single_layer)

DEFAULT_MATCHER = "cnn_mobilenet_v2"
VERIFIED = "_verified"
"""Suffix of ``cnn_<backbone>_verified``, the paper's matcher with its ambiguous peaks verified."""
HALVES = "_halves"
"""Suffix of ``hncc_<backbone>_halves``, the hierarchical matcher scoring the template's best half."""
LOOKALIKES = "_lookalikes"
"""Suffix of an ``hncc_`` matcher that explains away look-alikes in the template's picture."""
CASCADED = "_cascade"
"""Last suffix of an ``hncc_`` matcher whose whole template's first pass decides the unambiguous frames."""
SCALE_MATCHER = "hncc_mobilenet_v2"
"""The matcher used where the state needs the scale error (3-axis actions): it estimates scale."""
MATCHER_NAMES = ("sift", "orb", "pixel_ncc", *(f"cnn_{b}" for b in BACKBONES),
                 *(f"cnn_{b}{VERIFIED}" for b in VERIFIED_BACKBONES), *(f"hncc_{b}" for b in HIERARCHIES),
                 *(f"hncc_{b}{HALVES}" for b in HIERARCHIES),
                 *(f"hncc_{b}{parts}{LOOKALIKES}" for b in HIERARCHIES for parts in ("", HALVES)),
                 *(f"hncc_{b}{HALVES}{LOOKALIKES}{CASCADED}" for b in HIERARCHIES))
SCALE_MATCHERS = tuple(name for name in MATCHER_NAMES if name.startswith("hncc_"))
"""The matchers that estimate scale (with their default template scales), as a 3-axis state needs."""
MatcherName = Literal[MATCHER_NAMES]
"""A matcher name, as a type (command lines list the choices)."""


def _hncc_spec(name: str) -> tuple[str, str, bool, bool] | None:
    """The ``HIERARCHIES`` key, the ``PARTS`` (``hncc_<backbone>``: "whole", ``hncc_<backbone>_halves``:
    "halves"), whether it explains away look-alikes (``_lookalikes``) and whether it is a cascade
    (``_cascade`` last) of an hncc name in ``MATCHER_NAMES``; None for other names."""
    if name not in MATCHER_NAMES:
        return None
    cascade = name.endswith(CASCADED)
    stem = name.removesuffix(CASCADED)
    look_alikes = stem.endswith(LOOKALIKES)
    stem = stem.removesuffix(LOOKALIKES)
    hierarchy = stem.removeprefix("hncc_").removesuffix(HALVES)
    if hierarchy not in HIERARCHIES:
        return None
    parts = {f"hncc_{hierarchy}": "whole", f"hncc_{hierarchy}{HALVES}": "halves"}.get(stem)
    return None if parts is None else (hierarchy, parts, look_alikes, cascade)


def matcher_settings(name: str) -> dict:
    """What the output of matcher ``name`` depends on besides its name, for datasets and runs to
    record: an ``hncc_*`` matcher's taps (``"hncc_taps": "1,4.conv.0,7.conv.0"``) and its default
    verification of ambiguous peaks (``"hncc_verification"``, ``Verification.setting``), which changed
    under the same name (``hncc_*_halves`` too: its halves are in its name), and for ``_lookalikes``
    their settings (``"hncc_look_alikes"``, ``LookAlikes.setting``), for ``_cascade`` its ambiguity
    (``"hncc_cascade"``, ``CASCADE``); a ``cnn_*_verified``
    matcher's verification (``"verification"``); ``{}`` for the other matchers."""
    hncc = _hncc_spec(name)
    if hncc is not None:
        hierarchy, parts, look_alikes, cascade = hncc
        return {"hncc_taps": ",".join(HIERARCHIES[hierarchy].taps),
                "hncc_verification": PART_VERIFICATIONS[parts].setting(),
                **({"hncc_look_alikes": LOOK_ALIKES.setting()} if look_alikes else {}),
                **({"hncc_cascade": str(CASCADE)} if cascade else {})}
    if name.startswith("cnn_") and name.endswith(VERIFIED):
        return {"verification": SINGLE_LAYER_VERIFICATION.setting()}
    return {}


def make_matcher(name: str = DEFAULT_MATCHER, **deep_kwargs) -> TemplateMatcher:
    """A matcher by name (one of MATCHER_NAMES); ``deep_kwargs`` go to ``DeepNCCMatcher`` or
    ``HierarchicalNCCMatcher`` (device, scales, ...)."""
    if name in ("sift", "orb"):
        return KeypointMatcher(name)
    if name == "pixel_ncc":
        return PixelNCCMatcher()
    backbone = name.removeprefix("cnn_").removesuffix(VERIFIED)
    if name == f"cnn_{backbone}{VERIFIED}" and backbone in VERIFIED_BACKBONES:
        return verified_single_layer(backbone, **deep_kwargs)
    if name.startswith("cnn_") and name[4:] in BACKBONES:
        return DeepNCCMatcher(name[4:], **deep_kwargs)
    hncc = _hncc_spec(name)
    if hncc is not None:
        hierarchy, parts, look_alikes, cascade = hncc
        return HierarchicalNCCMatcher(hierarchy, parts=parts, look_alikes=LOOK_ALIKES if look_alikes else None,
                                      cascade=CASCADE if cascade else None, name=name, **deep_kwargs)
    raise ValueError(f"unknown matcher {name!r}; choose from {MATCHER_NAMES}")


__all__ = ["DEFAULT_MATCHER", "MATCHER_NAMES", "SCALE_MATCHER", "SCALE_MATCHERS", "MatcherName", "DeepNCCMatcher", "HierarchicalNCCMatcher",
           "KeypointMatcher", "PixelNCCMatcher", "TemplateMatcher", "make_matcher", "matcher_settings"]
