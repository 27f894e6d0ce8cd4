"""Matcher configurations and presets (``pipeline.perception.config``) and the per-variant recipes
(``pipeline.recipes``) that the collection and training configs start from."""

import json
from pathlib import Path

import pytest

import tasks
from pipeline.data.collect import CollectConfig
from pipeline.perception import PRESET_NAMES, PRESETS, MatcherConfig, make_matcher, matcher_config
from pipeline.perception.backbones import BACKBONES
from pipeline.perception.hierarchical import (CASCADE, DEFAULT_SCALES, HIERARCHIES, LOOK_ALIKES, PART_VERIFICATIONS,
                                               LookAlikes, Verification)
from pipeline.perception.weights import MissingWeightsError, checkpoint_path, seed_mobilenet_v2
from pipeline.recipes import RECIPES, demos_root, variant_in
from pipeline.rl.sac import SACConfig
from pipeline.rl.train import TrainConfig, WarmStartConfig
from pipeline.servo_state import relocalise_problem, scale_matcher_problem
from tasks.visual_servo import variant_action_dim

SCALE_PRESETS = {"scale", "robust", "robust_cascade"}


# ---------------------------------------------------------------- configurations
@pytest.mark.parametrize("name", PRESET_NAMES)
def test_every_preset_round_trips_through_its_json_record(name):
    record = PRESETS[name].to_record()
    stored = json.loads(json.dumps(record))  # what a dataset's run log or a run's config.json holds
    assert stored == record
    rebuilt = MatcherConfig.from_record(stored)
    assert rebuilt == PRESETS[name] and rebuilt.name == name
    assert rebuilt.to_record() == record


def test_the_presets_are_the_documented_settings():
    assert set(PRESET_NAMES) == set(PRESETS) == {"paper", "paper_verified", "scale", "robust", "robust_cascade", "photo",
                                                 "pixel_ncc", "sift", "orb"}
    assert PRESETS["paper"] == MatcherConfig() and PRESETS["paper"].method == "single_layer"
    scale = PRESETS["scale"]
    assert (scale.method, scale.scales, scale.verification, scale.parts) == ("fused", DEFAULT_SCALES,
                                                                             PART_VERIFICATIONS["whole"], "whole")
    hierarchy = HIERARCHIES["mobilenet_v2"]
    assert (scale.taps, scale.tap_weights, scale.tap_centrings) == (hierarchy.taps, hierarchy.weights,
                                                                     hierarchy.centrings)
    assert PRESETS["robust"] == scale.replace(parts="halves", verification=PART_VERIFICATIONS["halves"],
                                              look_alikes=LOOK_ALIKES)
    assert PRESETS["robust_cascade"] == PRESETS["robust"].replace(cascade=CASCADE)
    photo = PRESETS["photo"]
    assert photo.scales == (1.0,) and photo.verification is None and photo.look_alikes == LOOK_ALIKES
    assert [n for n, c in PRESETS.items() if c.needs_context] == ["robust", "robust_cascade", "photo"]
    assert [n for n, c in PRESETS.items() if c.is_deep] == ["paper", "paper_verified", "scale", "robust",
                                                            "robust_cascade", "photo"]


def test_equal_settings_compare_equal_and_a_changed_field_does_not():
    assert MatcherConfig("fused") == MatcherConfig("fused", taps=HIERARCHIES["mobilenet_v2"].taps)  # filled in
    assert MatcherConfig("fused", scales=(1.41, 1.0)) == MatcherConfig("fused", scales=(1.0, 1.41))  # sorted
    assert PRESETS["scale"].replace(verification=PART_VERIFICATIONS["whole"]) == PRESETS["scale"]
    changed = [PRESETS["scale"].replace(scales=(1.0,)), PRESETS["scale"].replace(tap_weights=(1.0, 2.0, 0.0)),
               PRESETS["scale"].replace(tap_centrings=("window",) * 3), PRESETS["scale"].replace(parts="halves"),
               PRESETS["scale"].replace(verification=None), PRESETS["scale"].replace(look_alikes=LookAlikes(count=2)),
               PRESETS["scale"].replace(verification=Verification(candidates=4)),
               PRESETS["scale"].replace(backbone="vgg16")]
    for config in changed:
        assert config != PRESETS["scale"] and config.to_record() != PRESETS["scale"].to_record()
        assert config.name not in PRESETS and config.name.startswith(("scale(", "robust("))
    assert PRESETS["scale"].replace(scales=(1.0,)).name == "scale(scales=(1.0,))"


def test_replace_refills_the_tap_fields_when_the_backbone_or_taps_change():
    vgg = PRESETS["scale"].replace(backbone="vgg16")
    hierarchy = HIERARCHIES["vgg16"]
    assert (vgg.taps, vgg.tap_weights, vgg.tap_centrings) == (hierarchy.taps, hierarchy.weights, hierarchy.centrings)
    assert vgg.scales == PRESETS["scale"].scales and vgg.verification == PRESETS["scale"].verification
    two = PRESETS["scale"].replace(taps=("1", "4.conv.0"))  # taps of no hierarchy: equal weights, Eq. 1
    assert (two.tap_weights, two.tap_centrings) == ((1.0, 1.0), ("window", "window"))
    assert PRESETS["scale"].replace(taps=HIERARCHIES["mobilenet_v2"].taps) == PRESETS["scale"]
    kept = PRESETS["scale"].replace(scales=(1.0,))  # other changes keep the tap fields
    assert kept.tap_weights == PRESETS["scale"].tap_weights and kept.tap_centrings == PRESETS["scale"].tap_centrings


@pytest.mark.parametrize("config, field", [
    (dict(method="single_layer", verification=Verification()), "verification"),
    (dict(method="single_layer", parts="halves"), "parts"),
    (dict(method="fused", cascade=0.7), "cascade"),
    (dict(method="fused", parts="halves", cascade=1.5), "cascade"),
    (dict(method="fused", tap_weights=(1.0, 2.0)), "tap weight"),
    (dict(method="fused", tap_weights=(0.0, 0.0, 0.0)), "tap weight"),
    (dict(method="fused", tap_centrings=("window", "mean", "image")), "centring"),
    (dict(method="fused", parts="thirds"), "parts"),
    (dict(method="fused", scales=(0.0, 1.0)), "scales"),
    (dict(method="fused", backbone="resnet18"), "backbone"),
    (dict(method="sift", scales=(1.0, 2.0)), "scales"),
    (dict(method="hog"), "method"),
])
def test_invalid_configurations_are_refused_naming_the_field(config, field):
    with pytest.raises(ValueError, match=field):
        MatcherConfig(**config)


def test_a_cascade_with_halves_or_look_alikes_is_valid():
    assert MatcherConfig("fused", parts="halves", cascade=0.7).cascade == 0.7
    assert MatcherConfig("fused", look_alikes=LOOK_ALIKES, cascade=0.7).needs_context


def test_records_of_something_else_are_refused():
    with pytest.raises(TypeError):
        MatcherConfig.from_record(PRESETS["scale"].to_record() | {"hncc_taps": "1,4.conv.0,7.conv.0"})
    with pytest.raises(ValueError, match="unknown matcher 'hncc_mobilenet_v2'"):
        matcher_config("hncc_mobilenet_v2")
    assert matcher_config("robust") is PRESETS["robust"] and matcher_config(PRESETS["photo"]) is PRESETS["photo"]


def test_estimates_scale_exactly_for_the_scale_presets():
    assert {name for name, config in PRESETS.items() if config.estimates_scale} == SCALE_PRESETS
    assert not PRESETS["scale"].replace(scales=(1.0,)).estimates_scale  # one template scale: sigma is always 1


# ---------------------------------------------------------------- built matchers
@pytest.fixture(scope="module")
def weights():
    seed_mobilenet_v2()


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_a_built_preset_carries_its_name_and_configuration(weights, name):
    matcher = make_matcher(name)
    assert matcher.name == name and matcher.config == PRESETS[name]
    assert matcher.estimates_scale == (name in SCALE_PRESETS) == PRESETS[name].estimates_scale
    assert matcher.uses_context == PRESETS[name].needs_context
    if PRESETS[name].method == "fused":
        config = PRESETS[name]
        assert (matcher.weights, matcher.centrings, matcher.scales) == (config.tap_weights, config.tap_centrings,
                                                                        config.scales)
        assert (matcher.parts, matcher.verification, matcher.look_alikes, matcher.cascade) == (
            config.parts, config.verification, config.look_alikes, config.cascade)
        assert tuple(tap.module for tap in matcher.extractor.taps) == config.taps


def test_a_modified_configuration_is_built_under_its_own_name(weights):
    config = PRESETS["scale"].replace(scales=(1.0,), verification=None)
    matcher = make_matcher(config)
    assert matcher.config == config and matcher.name == config.name != "scale"
    assert matcher.scales == (1.0,) and matcher.verification is None and not matcher.estimates_scale
    assert make_matcher().name == "paper"  # the paper's matcher by default


@pytest.mark.skipif(checkpoint_path(BACKBONES["vgg16"].weights).is_file(), reason="the VGG-16 weights are present")
@pytest.mark.parametrize("method", ["single_layer", "fused"])
def test_a_vgg16_configuration_without_its_weights_fails_naming_the_file(method):
    with pytest.raises(MissingWeightsError, match=checkpoint_path(BACKBONES["vgg16"].weights).name):
        make_matcher(MatcherConfig(method, backbone="vgg16"))
    with pytest.raises(MissingWeightsError, match="vgg16"):
        make_matcher(PRESETS["robust"].replace(backbone="vgg16"))


# ---------------------------------------------------------------- recipes
def test_there_is_one_recipe_per_task_variant():
    assert tuple(RECIPES) == tuple(tasks.VARIANTS)
    assert all(recipe.matcher in PRESETS for recipe in RECIPES.values())
    assert {v: demos_root(v) for v in RECIPES} == {v: f"datasets/{v}_demos" for v in tasks.VARIANTS}


@pytest.mark.parametrize("variant", tasks.VARIANTS)
def test_every_recipe_passes_the_scripts_own_checks(variant):
    """A 3-axis variant's state holds e_s, so its recipe's matcher estimates scale; relocalisation is
    only asked for where the goal registration runs."""
    recipe, axes = RECIPES[variant], variant_action_dim(variant)
    if axes == 3:
        assert PRESETS[recipe.matcher].estimates_scale
    config = PRESETS[recipe.matcher]
    assert scale_matcher_problem(axes, config.name, config.estimates_scale) is None
    assert relocalise_problem(axes, "goal_registration", recipe.relocalise) is None


def test_the_recipes_hold_the_measured_settings():
    assert RECIPES["default"].matcher == "paper" and RECIPES["default"].noise == 0.3
    realistic = RECIPES["realistic"]
    assert (realistic.matcher, realistic.relocalise, realistic.prior_weight, realistic.previous_action_noise) == (
        "robust", 8, 2.5, 0.5)
    uncalibrated = RECIPES["uncalibrated"]
    assert (uncalibrated.history, uncalibrated.probe_steps, uncalibrated.mount_features,
            uncalibrated.mount_rotation_augment) == (4, 2, True, True)
    hard = RECIPES["hard"]  # the two above composed
    assert (hard.matcher, hard.relocalise, hard.history, hard.probe_steps, hard.mount_features) == ("robust", 8, 4, 2,
                                                                                                   True)


@pytest.mark.parametrize("variant", tasks.VARIANTS)
def test_collect_config_for_a_variant_carries_its_recipe(variant):
    recipe, config = RECIPES[variant], CollectConfig.for_variant(variant)
    assert config.variant == variant
    assert (config.matcher, config.noise, config.history, config.probe_steps, config.relocalise) == (
        recipe.matcher, recipe.noise, recipe.history, recipe.probe_steps, recipe.relocalise)
    assert config.data_settings()["matcher"] == PRESETS[recipe.matcher].to_record()
    overridden = CollectConfig.for_variant(variant, noise=0.0, matcher="pixel_ncc")
    assert (overridden.noise, overridden.matcher, overridden.history) == (0.0, "pixel_ncc", recipe.history)


@pytest.mark.parametrize("variant", tasks.VARIANTS)
def test_train_config_for_a_variant_carries_its_recipe(variant):
    recipe, config = RECIPES[variant], TrainConfig.for_variant(variant)
    assert config.variant == variant
    assert (config.matcher, config.history, config.relocalise, config.online_episodes) == (
        recipe.matcher, recipe.history, recipe.relocalise, recipe.online_episodes)
    assert config.demos == Path(demos_root(variant))
    assert (config.warmstart.prior_weight, config.warmstart.previous_action_noise) == (
        recipe.prior_weight, recipe.previous_action_noise)
    assert (config.sac.mount_features, config.sac.mount_rotation_augment) == (
        recipe.mount_features, recipe.mount_rotation_augment)
    assert config.out == Path("runs") / f"{variant}_scratch_seed0"
    overridden = TrainConfig.for_variant(variant, history=6, seed=3, bc_warmstart=True)
    assert (overridden.history, overridden.matcher, overridden.out) == (6, recipe.matcher,
                                                                         Path("runs") / f"{variant}_warm_seed3")


def test_the_plain_configs_are_the_default_variant_s_recipe():
    assert TrainConfig() == TrainConfig.for_variant("default")
    assert CollectConfig() == CollectConfig.for_variant("default")
    default = TrainConfig()
    assert (default.matcher, default.relocalise, default.demos) == ("paper", 0, Path("datasets/default_demos"))
    assert default.warmstart == WarmStartConfig() and default.sac == SACConfig()
    assert (CollectConfig().noise, CollectConfig().matcher, CollectConfig().relocalise) == (0.3, "paper", 0)
    assert TrainConfig().out == Path("runs/default_scratch_seed0")
    assert TrainConfig(agent="pixels", seed=2).out == Path("runs/default_pixels_seed2")
    assert TrainConfig(out=Path("elsewhere")).out == Path("elsewhere")


# ---------------------------------------------------------------- --variant on the command line
@pytest.mark.parametrize("argv, variant", [
    (["--variant", "realistic"], "realistic"),
    (["--variant=hard"], "hard"),
    (["--episodes", "3", "--variant", "uncalibrated", "--seed", "1"], "uncalibrated"),
    ([], "default"),
    (["--episodes", "3"], "default"),
    (["--variant"], "default"),  # no value: tyro's parse reports it
])
def test_variant_in_reads_the_variant_before_the_full_parse(argv, variant):
    assert variant_in(argv) == variant


@pytest.mark.parametrize("argv", [["--variant", "clutter"], ["--variant=Default"]])
def test_variant_in_exits_on_an_unknown_variant_naming_the_choices(argv):
    with pytest.raises(SystemExit, match=", ".join(tasks.VARIANTS)):
        variant_in(argv)
