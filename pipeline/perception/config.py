"""What a template matcher computes, as one frozen dataclass, and the named presets.

``MatcherConfig`` holds every setting a match depends on (method, backbone, taps and their fusion
weights and centrings, template scales, parts, verification of ambiguous peaks, look-alikes,
cascade), so two equal configurations give the same matches: datasets and checkpoints store
``config.to_record()`` and demos fit an agent when the records are equal. ``PRESETS`` names the
configurations the recipes and the reported figures use (``docs/design.md``, "Matcher"):

- ``paper``: the paper's matcher, NCC (Eq. 1) on one MobileNetV2 layer (its stem block, ``DeepNCCMatcher``);
- ``paper_verified``: the same layer, ambiguous peaks matched again at twice the resolution;
- ``scale``: three taps fused over five template scales, verified; estimates scale (3-axis states);
- ``robust``: ``scale`` scoring the template's best half and explaining away look-alikes from the
  goal image (cluttered, occluding scenes: the realistic recipe's matcher);
- ``robust_cascade``: ``robust`` behind the whole template's first pass, which decides the clear frames;
- ``photo``: three taps at one scale with look-alikes, unverified (the best on real photographs);
- ``pixel_ncc``, ``sift``, ``orb``: the classical baselines.
"""

from dataclasses import asdict, dataclass, fields, replace
from typing import Literal

from pipeline.perception.backbones import BACKBONES
from pipeline.perception.hierarchical import (CASCADE, DEFAULT_SCALES, HIERARCHIES, LOOK_ALIKES, PART_VERIFICATIONS,
                                               PARTS, SINGLE_LAYER_VERIFICATION, LookAlikes, Verification)
from pipeline.perception.ncc import CENTRINGS

Method = Literal["single_layer", "fused", "pixel_ncc", "sift", "orb"]
METHODS = ("single_layer", "fused", "pixel_ncc", "sift", "orb")
DEEP_METHODS = ("single_layer", "fused")


@dataclass(frozen=True)
class MatcherConfig:
    """One matcher's settings; ``make_matcher(config)`` builds it.

    method: ``single_layer`` (NCC on one CNN layer, the paper's; ``DeepNCCMatcher``), ``fused`` (NCC
        fused over several layers and template scales; ``HierarchicalNCCMatcher``) or a classical
        baseline (``pixel_ncc``, ``sift``, ``orb``; every other field stays at its default).
    backbone: torchvision ImageNet model (``backbones.BACKBONES``) of the deep methods.
    taps, tap_weights, tap_centrings: ``fused`` only: modules of ``backbone.features`` read, their
        fusion weights (0 leaves a tap out) and channel centrings (``ncc.CENTRINGS``); empty: the
        backbone's ``HIERARCHIES`` entry (filled in, so equal settings compare equal).
    scales: template resize factors searched (more than one: the matcher estimates scale).
    parts: ``fused`` only: ``whole`` or ``halves`` (each place scored by the template's best half).
    verification: ``fused`` only: how ambiguous peaks are matched again (None: never).
    look_alikes: ``fused`` only: how look-alikes in the template's picture are explained away (None: not).
    cascade: ``fused`` only: runner-up / best ratio up to which the whole template's first pass decides
        (None: no cascade; needs ``halves`` or look-alikes to escalate to).
    """

    method: Method = "single_layer"
    backbone: str = "mobilenet_v2"
    taps: tuple[str, ...] = ()
    tap_weights: tuple[float, ...] = ()
    tap_centrings: tuple[str, ...] = ()
    scales: tuple[float, ...] = (1.0,)
    parts: Literal["whole", "halves"] = "whole"
    verification: Verification | None = None
    look_alikes: LookAlikes | None = None
    cascade: float | None = None

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown matcher method {self.method!r}; choose from {METHODS}")
        if self.method not in DEEP_METHODS:
            changed = [f.name for f in fields(self) if f.name != "method" and getattr(self, f.name) != f.default]
            if changed:
                raise ValueError(f"the {self.method} matcher has no settings; drop {', '.join(changed)}")
            return
        if self.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r}; choose from {sorted(BACKBONES)}")
        if not self.scales or min(self.scales) <= 0:
            raise ValueError(f"scales must be positive template resize factors, got {self.scales}")
        object.__setattr__(self, "scales", tuple(sorted(float(s) for s in self.scales)))
        if self.method == "single_layer":
            fused_only = [name for name in ("taps", "tap_weights", "tap_centrings", "verification", "look_alikes",
                                            "cascade") if getattr(self, name)]
            fused_only += ["parts"] if self.parts != "whole" else []
            if fused_only:
                raise ValueError(f"{', '.join(fused_only)} need method='fused' (the single layer has one tap and "
                                 "no second pass)")
            return
        self._fill_taps()
        if self.parts not in PARTS:
            raise ValueError(f"parts must be one of {PARTS}, got {self.parts!r}")
        if self.cascade is not None and not 0 < self.cascade < 1:
            raise ValueError(f"cascade is a runner-up / best score ratio in (0, 1), got {self.cascade}")
        if self.cascade is not None and self.parts == "whole" and self.look_alikes is None:
            raise ValueError("a cascade escalates to the template's halves or its look-alikes; set parts='halves' "
                             "or look_alikes")

    def _fill_taps(self) -> None:
        """Empty tap fields -> the backbone's hierarchy (or equal weights and Eq. 1 for given taps); checked."""
        hierarchy = HIERARCHIES.get(self.backbone)
        if not self.taps and hierarchy is None:
            raise ValueError(f"no tap hierarchy for {self.backbone!r}; give taps or choose from {sorted(HIERARCHIES)}")
        default = hierarchy if not self.taps or (hierarchy and self.taps == hierarchy.taps) else None
        taps = self.taps or default.taps
        weights = self.tap_weights or (default.weights if default else (1.0,) * len(taps))
        centrings = self.tap_centrings or (default.centrings if default else ("window",) * len(taps))
        names = ", ".join(taps)
        if len(weights) != len(taps) or min(weights) < 0 or sum(weights) <= 0:
            raise ValueError(f"need one non-negative tap weight per tap ({names}), not all 0; got {tuple(weights)}")
        if len(centrings) != len(taps) or not set(centrings) <= set(CENTRINGS):
            raise ValueError(f"need one centring per tap ({names}) from {CENTRINGS}; got {tuple(centrings)}")
        object.__setattr__(self, "taps", tuple(taps))
        object.__setattr__(self, "tap_weights", tuple(float(w) for w in weights))
        object.__setattr__(self, "tap_centrings", tuple(centrings))

    @property
    def is_deep(self) -> bool:
        """Whether it runs a CNN (and takes a torch device)."""
        return self.method in DEEP_METHODS

    @property
    def estimates_scale(self) -> bool:
        """Whether it estimates the target's scale (a 3-axis state's e_s needs one that does)."""
        return self.method == "fused" and len(self.scales) > 1

    @property
    def needs_context(self) -> bool:
        """Whether it needs the picture its template was cut from (``prepare_in_context``)."""
        return self.look_alikes is not None

    @property
    def name(self) -> str:
        """The preset's name if it is one, else ``custom(<what differs from the nearest preset>)``."""
        for name, preset in PRESETS.items():
            if preset == self:
                return name
        def differing(preset: MatcherConfig) -> list[str]:
            return [f"{f.name}={getattr(self, f.name)}" for f in fields(self)
                    if getattr(self, f.name) != getattr(preset, f.name)]
        nearest = min((name for name, preset in PRESETS.items() if preset.method == self.method),
                      key=lambda name: len(differing(PRESETS[name])))
        return f"{nearest}({', '.join(differing(PRESETS[nearest]))})"

    def to_record(self) -> dict:
        """JSON-able settings (nested dataclasses as dicts, tuples as lists), as datasets and runs store them."""
        def plain(value):
            if isinstance(value, dict):
                return {k: plain(v) for k, v in value.items()}
            return list(value) if isinstance(value, tuple) else value
        return {k: plain(v) for k, v in asdict(self).items()}

    @classmethod
    def from_record(cls, record: dict) -> "MatcherConfig":
        """The configuration ``to_record`` wrote (``TypeError``/``ValueError`` on anything else)."""
        nested = {"verification": Verification, "look_alikes": LookAlikes}
        values = {k: (nested[k](**v) if k in nested and v is not None else tuple(v) if isinstance(v, list) else v)
                  for k, v in record.items()}
        return cls(**values)

    def replace(self, **changes) -> "MatcherConfig":
        """A copy with ``changes``; tap fields are refilled when the backbone or taps change."""
        if {"backbone", "taps"} & set(changes):
            changes = {"tap_weights": (), "tap_centrings": (), **changes}
            changes.setdefault("taps", ())
        return replace(self, **changes)


_SCALE = MatcherConfig("fused", scales=DEFAULT_SCALES, verification=PART_VERIFICATIONS["whole"])
_ROBUST = replace(_SCALE, parts="halves", verification=PART_VERIFICATIONS["halves"], look_alikes=LOOK_ALIKES)
PRESETS: dict[str, MatcherConfig] = {
    "paper": MatcherConfig(),
    "paper_verified": MatcherConfig("fused", taps=(str(BACKBONES["mobilenet_v2"].depth - 1),), tap_weights=(1.0,),
                                    tap_centrings=("window",), verification=SINGLE_LAYER_VERIFICATION),
    "scale": _SCALE,
    "robust": _ROBUST,
    "robust_cascade": replace(_ROBUST, cascade=CASCADE),
    "photo": MatcherConfig("fused", look_alikes=LOOK_ALIKES),
    "pixel_ncc": MatcherConfig("pixel_ncc"),
    "sift": MatcherConfig("sift"),
    "orb": MatcherConfig("orb"),
}
"""The named matchers (module docstring); ``--matcher NAME`` on every script picks one."""
PRESET_NAMES = tuple(PRESETS)
MatcherPreset = Literal[PRESET_NAMES]
"""A preset's name, as a type (command lines list the choices)."""


def matcher_config(matcher: "MatcherConfig | str") -> MatcherConfig:
    """A configuration, or a preset's by name (``ValueError`` naming the presets otherwise)."""
    if isinstance(matcher, MatcherConfig):
        return matcher
    if matcher not in PRESETS:
        raise ValueError(f"unknown matcher {matcher!r}; choose a preset from {PRESET_NAMES}")
    return PRESETS[matcher]
