"""Each task variant's measured-best recipe for the chain collect -> train -> evaluate, in one table.

``--variant X`` on ``collect_demos.py``, ``train_sac.py``, ``evaluate.py`` and ``benchmark_matching.py``
starts from ``RECIPES[X]`` (``CollectConfig.for_variant``, ``TrainConfig.for_variant``); every field
stays overridable by its own flag, and every dataset and run records the configuration it resolved
to. What each value bought is in ``docs/design.md`` (the section named beside it) and the figures
with their commands in ``docs/results.md``.
"""

from dataclasses import dataclass

from pipeline.perception.config import MatcherPreset


@dataclass(frozen=True)
class Recipe:
    """The settings of one variant's chain.

    matcher: the matcher preset that makes the state s(t) (``perception.config.PRESETS``).
    demo_episodes: expert episodes ``collect_demos.py`` records.
    noise: DART noise std on the executed expert action (normalised units; recoveries in the demos).
    history: past per-step states stacked into the policy state.
    probe_steps: steps at each episode's start in which the expert probes the camera mount.
    relocalise: places the goal registration checks where the match registers weakly (0: off).
    online_episodes: online SAC episodes after the warm start.
    prior_weight, previous_action_noise: the warm start's pull to the BC actor on online samples and
        the noise on a(t-1) in the actor's training states (``WarmStartConfig``).
    mount_features, mount_rotation_augment: the mount identified from the history as an input, and
        image errors turned by random mount angles in every batch (``SACConfig``).
    """

    matcher: MatcherPreset
    demo_episodes: int = 50
    noise: float = 0.3
    history: int = 0
    probe_steps: int = 0
    relocalise: int = 0
    online_episodes: int = 100
    prior_weight: float = 0.0
    previous_action_noise: float = 0.0
    mount_features: bool = False
    mount_rotation_augment: bool = False


_UNCALIBRATED = dict(history=4, probe_steps=2, mount_features=True, mount_rotation_augment=True)
"""What an unknown camera mount needs: a history that shows how an action moves the image, an expert
that probes first so the history says so before the first servo step, and the mount read from it."""
_REALISTIC = dict(matcher="robust", relocalise=8, prior_weight=2.5, previous_action_noise=0.5)
"""What textured, cluttered scenes at varying height need: the matcher that sees half-hidden targets
and explains look-alikes away, relocalisation on the goal image, and fine-tuning held near the clone."""

RECIPES: dict[str, Recipe] = {
    # BC + SAC 97-98 %, 0.31-0.43 px over 3 seeds; clean demos end fine-tuning at 1.29 px (docs/design.md,
    # "Fine-tuning precision").
    "default": Recipe(matcher="paper"),
    # BC + SAC 100 % over 5 seeds (250/250), 0.43-0.53 px (docs/design.md, "Look-alikes explained away").
    "realistic": Recipe(**_REALISTIC),
    # BC + SAC 99-100 % over 3 seeds, 0.39-0.47 px, from 200 demos (docs/design.md, "Uncalibrated variant");
    # without history and probing BC succeeded in 1 of 20 held-out episodes.
    "uncalibrated": Recipe(matcher="paper", demo_episodes=200, online_episodes=50, **_UNCALIBRATED),
    # Composed from the two above; not measured as a chain.
    "hard": Recipe(demo_episodes=200, **_REALISTIC, **_UNCALIBRATED),
}


def demos_root(variant: str) -> str:
    """Where ``collect_demos.py --variant X`` records and ``train_sac.py --variant X`` reads (relative path)."""
    return f"datasets/{variant}_demos"


def variant_in(argv: list[str]) -> str:
    """The ``--variant`` a command line asks for (``default`` if none), read before the full parse so
    that the variant's recipe can be the parse's defaults; an unknown one exits with the choices."""
    for i, word in enumerate(argv):
        value = word.split("=", 1)[1] if word.startswith("--variant=") else (
            argv[i + 1] if word == "--variant" and i + 1 < len(argv) else None)
        if value is not None:
            if value not in RECIPES:
                raise SystemExit(f"--variant {value!r}: choose from {', '.join(RECIPES)}")
            return value
    return "default"
