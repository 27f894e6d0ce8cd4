"""The 3-axis state's scale error from registering the wrist image on the goal image."""

import dataclasses
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from pictures import is_figure, read_png

from pipeline.perception.goal_registration import GoalRegistration

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))  # collect_demos, evaluate, ...
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts" / "bench"))


def textured_goal(seed: int = 0) -> np.ndarray:
    """A 256 px RGB picture with structure at several scales (smoothed noise)."""
    rng = np.random.default_rng(seed)
    layers = [cv2.resize(rng.uniform(0, 255, (n, n, 3)).astype(np.float32), (256, 256), interpolation=cv2.INTER_CUBIC)
              for n in (8, 32, 96)]
    return np.clip(sum(layers) / 3, 0, 255).astype(np.uint8)


def zoomed(goal: np.ndarray, sigma: float, goal_centre, centre) -> np.ndarray:
    """The view in which goal point q appears at centre + sigma (q - goal_centre)."""
    to_goal = np.array([[1 / sigma, 0, goal_centre[0] - centre[0] / sigma],
                        [0, 1 / sigma, goal_centre[1] - centre[1] / sigma]], np.float32)
    return cv2.warpAffine(goal, to_goal, (256, 256), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("sigma", [0.72, 0.9, 1.0, 1.035, 1.2, 1.4])
def test_recovers_a_known_scale_about_the_matched_centres(sigma):
    registration = GoalRegistration()
    goal = textured_goal()
    goal_centre, centre = (127.5, 130.0), (140.2, 115.7)
    view = zoomed(goal, sigma, goal_centre, centre)
    log_sigma, score = registration.log_scale(torch.from_numpy(view[None]), registration.prepare(torch.from_numpy(goal[None])),
                                              torch.tensor([centre]), torch.tensor([goal_centre]))
    assert abs(float(log_sigma[0]) - np.log(sigma)) < 0.01
    assert float(score[0]) > 0.8


def test_the_registration_curve_shows_the_goal_window_that_matches_the_wrist_window(tmp_path):
    from pipeline.viz import save_registration_views

    registration = GoalRegistration()
    goal = textured_goal()
    goal_centre, centre = (127.5, 130.0), (140.2, 115.7)
    view = zoomed(goal, 1.2, goal_centre, centre)
    curve = registration.curve(torch.from_numpy(view), registration.prepare(torch.from_numpy(goal[None]))[0],
                               torch.tensor(centre), torch.tensor(goal_centre))
    assert abs(curve.log_scales[curve.best] - np.log(1.2)) <= (curve.log_scales[1] - curve.log_scales[0]) / 2 + 1e-9
    assert curve.scores[curve.best] == pytest.approx(float(registration.log_scale(
        torch.from_numpy(view[None]), registration.prepare(torch.from_numpy(goal[None])),
        torch.tensor([centre]), torch.tensor([goal_centre]))[1][0]), abs=1e-6)
    # the chosen goal window is the wrist window; the one at sigma = 1 is not
    ncc = lambda a, b: float(np.corrcoef(a.ravel(), b.ravel())[0, 1])  # noqa: E731
    unit = int(np.argmin(np.abs(curve.log_scales)))
    assert ncc(curve.wrist_window, curve.goal_windows[curve.best]) > 0.9 > ncc(curve.wrist_window, curve.goal_windows[unit])
    assert registration.curve(torch.from_numpy(view), registration.prepare(torch.from_numpy(goal[None]))[0],
                              torch.tensor((3.0, 100.0)), torch.tensor(goal_centre)) is None  # at the border
    picture = read_png(save_registration_views(tmp_path / "views.png", [("+1 cm", curve, float(np.log(1.2)))]))
    assert is_figure(picture, 10, 2.6)  # one view: its three windows and its curve in one row
    assert picture.std() > 10


def test_the_registration_s_ncc_is_opencv_s_best_score_over_the_shifts():
    from pipeline.perception.goal_registration import _best_ncc_over_shifts

    rng = np.random.default_rng(3)
    scene = cv2.GaussianBlur(rng.random((90, 90)).astype(np.float32) * 255, (0, 0), 2)
    region = np.ascontiguousarray(scene[10:75, 10:75])  # 65 px: 61 px windows, shifts of +-2
    windows = np.stack([scene[9 + k:70 + k, 12:73] + rng.normal(0, 3, (61, 61)).astype(np.float32)
                        for k in range(5)] + [np.full((61, 61), 7.0, np.float32)])
    expected = [cv2.matchTemplate(region, w, cv2.TM_CCOEFF_NORMED).max() for w in windows[:-1]]
    scores = _best_ncc_over_shifts(region, windows)
    np.testing.assert_allclose(scores[:-1], expected, atol=5e-5)
    assert scores[-1] == 0 and scores[1] > 0.9  # a flat window; the one 2 px off lies within the shifts


def test_no_estimate_near_the_border_for_a_lost_match_or_a_wrong_place():
    registration = GoalRegistration()
    goal = textured_goal()
    goals = registration.prepare(torch.from_numpy(np.stack([goal] * 3)))
    views = torch.from_numpy(np.stack([zoomed(goal, 1.1, (128, 128), (128, 128)), textured_goal(1), goal]))
    centres = torch.tensor([[8.0, 128.0], [128.0, 128.0], [float("nan"), 128.0]])
    log_sigma, _ = registration.log_scale(views, goals, centres, torch.full((3, 2), 128.0))
    assert torch.isnan(log_sigma).all()  # border; another picture (score below min_score); lost match


def test_realistic_scale_error_follows_the_camera_height():
    """At the goal xy, rendered from 2 cm below to 2 cm above the goal height under the servo
    phase's lighting and clutter: e_s = log(0.30 / h) to 0.015 (0.5 cm) on most scenes, and always
    of the right sign 1 cm away from the goal."""
    import gymnasium as gym

    import tasks
    from pipeline.perception import make_matcher
    from tasks.ur5e import HOME_CAMERA_HEIGHT

    env = gym.make(tasks.ENV_ID, variant="realistic", obs_mode="rgb")
    task = env.unwrapped
    matcher, registration = make_matcher("scale"), GoalRegistration()
    heights = HOME_CAMERA_HEIGHT + np.array([-0.02, -0.01, 0.0, 0.01, 0.02])
    errors = []
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        goal = obs["extra"]["goal_image"]
        prepared = matcher.prepare(obs["extra"]["template"])
        goal_centre, goals = matcher.match_batch(goal, prepared)[:, :2], registration.prepare(goal)
        for h, view in zip(heights, task.views_above_goal(heights)):
            centre = matcher.match_batch(view, prepared)[:, :2]
            log_sigma, _ = registration.log_scale(view, goals, centre, goal_centre)
            errors.append((float(log_sigma[0]), float(np.log(HOME_CAMERA_HEIGHT / h))))
        after = task.get_obs()["sensor_data"]["wrist"]["rgb"]
        assert torch.equal(after, obs["sensor_data"]["wrist"]["rgb"])  # the scene and arm were put back
    env.close()
    measured, true = np.array(errors).T
    assert np.mean(np.abs(measured - true) < 0.015) >= 0.8
    one_cm = np.abs(true) > 0.02
    assert np.all(np.sign(measured[one_cm]) == np.sign(true[one_cm]))


def test_benchmark_scale_prints_both_sources_and_draws_the_plot(tmp_path):
    import benchmark_scale

    results = benchmark_scale.main(["--scenes", "1", "--offsets-cm", "-1", "0", "1", "--out", str(tmp_path)])
    assert set(results["sources"]) == {"matcher", "goal_registration"}
    registration = results["sources"]["goal_registration"]
    assert registration["median_abs_error"] < 0.02 and set(registration["by_offset_cm"]) == {"-1.0", "+0.0", "+1.0"}
    assert is_figure(read_png(tmp_path / "e_s_vs_height.png"), 6, 4, dpi=120)
    assert json.loads((tmp_path / "config.json").read_text())["offsets_cm"] == [-1.0, 0.0, 1.0]
    views = read_png(tmp_path / "registration_views.png")
    assert is_figure(views, 10, 2.6 * 3)  # -1, 0 and +1 cm: one row each


def test_demos_of_a_three_axis_variant_record_their_scale_source_and_old_ones_are_refused(tmp_path):
    from pipeline.data.collect import CollectConfig
    from pipeline.rl.demos import check_demo_settings

    from pipeline.perception import PRESETS

    assert CollectConfig.for_variant("realistic").data_settings()["scale_source"] == "goal_registration"
    assert "scale_source" not in CollectConfig().data_settings()  # 2-axis states hold no e_s
    matcher = PRESETS["robust"].to_record()
    settings = dict(variant="realistic", history=0, matcher=matcher, scale_source="matcher")
    (tmp_path / "collect_runs.json").write_text(json.dumps([dict(settings=settings)]))
    with pytest.raises(ValueError, match="scale_source 'matcher' .demos. vs 'goal_registration'.*collect_demos.py"):
        check_demo_settings(tmp_path, variant="realistic", history=0, matcher=matcher, scale_source="goal_registration")
    check_demo_settings(tmp_path, variant="realistic", history=0, matcher=matcher, scale_source="matcher")


def test_demos_recorded_without_relocalisation_are_refused_by_an_agent_that_relocalises(tmp_path):
    from pipeline.data.collect import CollectConfig
    from pipeline.perception import PRESETS
    from pipeline.servo_state import scale_settings
    from pipeline.rl.demos import check_demo_settings

    assert CollectConfig.for_variant("realistic").data_settings()["relocalise"] == 8  # the realistic recipe's
    assert CollectConfig.for_variant("realistic", relocalise=0).data_settings()["relocalise"] == 0
    assert "relocalise" not in scale_settings(2)
    settings = dict(variant="realistic", history=0, scale_source="goal_registration", relocalise=0,
                    matcher=PRESETS["robust"].to_record())  # recorded with relocalisation off
    (tmp_path / "collect_runs.json").write_text(json.dumps([dict(settings=settings)]))
    check_demo_settings(tmp_path, variant="realistic", relocalise=0)
    with pytest.raises(ValueError, match="relocalise 0 .demos. vs 8 .agent.*--relocalise"):
        check_demo_settings(tmp_path, variant="realistic", relocalise=8)


def test_a_realistic_run_trained_on_the_matcher_scale_is_not_resumed(tmp_path):
    from pipeline.rl.train import ResumeMismatchError, TrainConfig, _resume_changes, run_settings

    cfg = TrainConfig.for_variant("realistic", out=tmp_path)
    assert run_settings(cfg)["scale_source"] == "goal_registration"
    assert "scale_source" not in run_settings(TrainConfig())
    old = {k: v for k, v in run_settings(cfg).items() if k != "scale_source"}  # a checkpoint from before
    with pytest.raises(ResumeMismatchError, match="scale_source"):
        _resume_changes(cfg, dict(settings=old))
    assert _resume_changes(cfg, dict(settings=run_settings(cfg))) == {}


def test_demos_and_runs_record_the_matcher_s_configuration_and_demos_of_another_or_of_a_name_are_refused(tmp_path):
    import re

    from pipeline.data.collect import CollectConfig
    from pipeline.perception import PRESETS
    from pipeline.rl.demos import DemoSettingsError, check_demo_settings, recorded_settings
    from pipeline.rl.train import TrainConfig, run_settings, train

    robust = PRESETS["robust"].to_record()
    assert robust["taps"] == ["1", "4.conv.0", "7.conv.0"] and robust["verification"]["candidates"] == 5
    assert CollectConfig.for_variant("realistic").data_settings()["matcher"] == robust
    assert CollectConfig().data_settings()["matcher"] == PRESETS["paper"].to_record()  # the default task's: the paper's
    assert run_settings(TrainConfig.for_variant("realistic", out=tmp_path))["matcher"] == robust
    agent = dict(variant="realistic", history=0, scale_source="goal_registration", matcher=robust)
    old = dict(variant="realistic", history=0, scale_source="goal_registration", matcher="hncc_mobilenet_v2")
    (tmp_path / "collect_runs.json").write_text(json.dumps([dict(settings=old)]))  # a matcher recorded by name
    assert recorded_settings(tmp_path) == old
    fix = f"python scripts/collect_demos.py --variant realistic --root {tmp_path} --overwrite"
    with pytest.raises(DemoSettingsError, match="recorded before matchers were recorded as configurations.*"
                                                + re.escape(fix)):
        check_demo_settings(tmp_path, **agent)
    other = old | dict(matcher=PRESETS["scale"].to_record())  # the whole template, no look-alikes
    (tmp_path / "collect_runs.json").write_text(json.dumps([dict(settings=other)]))
    with pytest.raises(DemoSettingsError) as error:
        check_demo_settings(tmp_path, **agent)
    message = str(error.value)
    assert "matcher.parts 'whole' (demos) vs 'halves' (agent)" in message and "matcher.look_alikes None (demos)" in message
    assert "matcher.verification" in message and "matcher.taps" not in message  # only the fields that differ
    run = tmp_path / "run"
    with pytest.raises(DemoSettingsError, match="matcher.parts"):  # train() refuses them before it writes
        train(TrainConfig.for_variant("realistic", bc_warmstart=True, demos=tmp_path, out=run))
    assert not run.exists()
    (tmp_path / "collect_runs.json").write_text(json.dumps([dict(settings=old | dict(matcher=robust))]))
    check_demo_settings(tmp_path, **agent)


def test_relocalisation_finds_the_target_that_the_template_alone_misses():
    """Held-out realistic episode 1,000,007: on the first frame the scale matcher picks another object
    165 px away (the small, dark, partly covered target is its 4th place). The goal registration
    scores the target's place 0.90 and the match not at all, so relocalisation moves the match onto
    the target; on a clear frame (1,000,001) it leaves the match alone. Off, nothing changes.
    Regression pins: both seeds and the 165 px come from the held-out realistic evaluation with the scale
    preset at commits 2aefe68 (1,000,007) and be94c4a (1,000,001); a renderer or task change may move them."""
    from pipeline.servo_env import make_servo_env

    env = make_servo_env("scale", variant="realistic")  # on by default where it applies
    try:
        assert env.relocalise == 8
        def first_match_error(seed: int, relocalised: bool | None) -> float:
            obs, _ = env.reset(seed=seed)
            assert (obs["relocalised"].tolist() if "relocalised" in obs else [None]) == [relocalised]
            return float(torch.linalg.norm(obs["matched_px"][0] - obs["extra"]["target_pixel"][0]))

        assert first_match_error(1_000_007, True) < 8 and env.relocalised == 1
        assert first_match_error(1_000_001, False) < 8 and env.relocalised == 1
        env.relocalise = 0
        assert first_match_error(1_000_007, None) > 100
    finally:
        env.close()
    with pytest.raises(ValueError, match="scale_source='goal_registration'"):
        make_servo_env("scale", variant="default", relocalise=8)


def test_a_match_that_jumps_to_a_look_alike_gives_way_to_the_place_near_the_last_match(monkeypatch):
    """Held-out realistic episode 1,000,073, IBVS on the halves + look-alikes matcher: at step 12 a look-alike
    about 110 px away outscores the target on the first grid (0.64 against 0.61) and registers 0.61, above
    the weak-match bar. Without the jump check, stepping towards it brought the target back the next step
    and the two took turns to the end (21.9 px); with it, the place near the last match (the target) is
    kept, and it stays on the target. Regression pin: the seed, the step and the scores come from the held-out
    realistic IBVS evaluation with the robust preset at commit b0e27a6."""
    from pipeline.evaluation import make_controller
    from pipeline.servo_state import RELOCALISE_JUMP_PX
    from pipeline.rollout import run_episode
    from pipeline.servo_env import make_servo_env

    from pipeline import servo_state

    env = make_servo_env("robust", variant="realistic")
    try:
        policy = make_controller("ibvs", env)
        episode = run_episode(env, policy, 1_000_073, record=True, max_steps=16)
        errors = [float(np.linalg.norm(m - t)) for m, t in zip(episode.matched_px, episode.true_px)]
        assert max(errors) < 8  # never on the look-alike
        assert episode.relocalised[12]  # the step whose first-grid best was the look-alike
        jumps = [float(np.linalg.norm(b - a)) for a, b in zip(episode.matched_px, episode.matched_px[1:])]
        assert max(jumps) < RELOCALISE_JUMP_PX
        monkeypatch.setattr(servo_state, "RELOCALISE_JUMP_PX", float("inf"))  # no jump check: the turns begin
        episode = run_episode(env, policy, 1_000_073, record=True, max_steps=15)
        errors = [float(np.linalg.norm(m - t)) for m, t in zip(episode.matched_px, episode.true_px)]
        assert errors[12] > 50 and errors[13] < 8 and errors[14] > 50
    finally:
        env.close()


def test_the_servo_env_reports_which_steps_the_cascade_escalated_and_episodes_count_them():
    """With the cascade matcher, ``obs["escalated"]`` is the first pass's verdict on that wrist image (what
    ``stands`` finds again), and the episode counts those steps. On held-out episode 1,000,073 a look-alike
    ties with the target on the first grid (the jump-check test above), so steps escalate."""
    from pipeline.evaluation import make_controller
    from pipeline.rollout import run_episode, summarize
    from pipeline.servo_env import make_servo_env

    env = make_servo_env("robust_cascade", variant="realistic")
    try:
        obs, _ = env.reset(seed=1_000_073)
        assert obs["escalated"].dtype == torch.bool and tuple(obs["escalated"].shape) == (1,)
        stands = env.matcher.stands(obs["sensor_data"]["wrist"]["rgb"], env._templates)
        assert obs["escalated"].tolist() == (~stands).tolist()
        episode = run_episode(env, make_controller("ibvs", env), 1_000_073, max_steps=16)
        assert 1 <= episode.escalated_steps <= episode.length
        assert summarize([episode])["escalated_step_share"] == pytest.approx(episode.escalated_steps / episode.length)
    finally:
        env.close()


def test_the_servo_env_gives_a_context_matcher_the_goal_image_and_its_look_alikes_find_the_target():
    """The same episode, 1,000,007, relocalisation off: prepared in its goal image, the look-alikes
    matcher explains away the object that the scale preset takes and finds the target on the first frame."""
    from pipeline.perception import PRESETS
    from pipeline.perception.hierarchical import LOOK_ALIKES
    from pipeline.servo_env import make_servo_env

    env = make_servo_env(PRESETS["scale"].replace(look_alikes=LOOK_ALIKES), variant="realistic", relocalise=0)
    try:
        obs, _ = env.reset(seed=1_000_007)
        assert len(env._templates.look_alikes) == 1 and env._templates.look_alikes[0].count == 4
        assert float(torch.linalg.norm(obs["matched_px"][0] - obs["extra"]["target_pixel"][0])) < 8
    finally:
        env.close()


def test_every_script_refuses_relocalisation_where_there_is_no_goal_registration_in_one_line(tmp_path):
    """--relocalise K on a 2-axis variant (or with the matcher's e_s) is refused by the arguments'
    check, naming the flag and the fix, before anything is built or written."""
    import collect_demos
    import evaluate
    import train_sac

    out = tmp_path / "out"
    for parse, extra in ((evaluate.parse_args, ["--controllers", "ibvs", "--out", str(out)]),
                         (train_sac.parse_args, ["--out", str(out)]),
                         (collect_demos.parse_args, ["--root", str(out)])):
        for variant in ("default", "uncalibrated"):
            with pytest.raises(SystemExit, match=f"--variant {variant} --relocalise 8: .*2-axis.*use 0"):
                parse(["--variant", variant, "--relocalise", "8", *extra])
        with pytest.raises(SystemExit, match="--relocalise -1: .*>= 0"):
            parse(["--variant", "realistic", "--relocalise", "-1", *extra])
        parse(["--variant", "default", "--relocalise", "0", *extra])  # off is always allowed
    with pytest.raises(SystemExit, match="scale_source='matcher': use 0"):
        evaluate.parse_args(["--variant", "realistic", "--scale-source", "matcher", "--relocalise", "8",
                             "--controllers", "ibvs"])
    assert not out.exists()


def test_every_script_refuses_a_matcher_without_a_scale_estimate_on_a_three_axis_variant_in_one_line(tmp_path):
    import collect_demos
    import evaluate
    import train_sac

    out = tmp_path / "out"
    for parse, extra in ((evaluate.parse_args, ["--controllers", "ibvs", "--out", str(out)]),
                         (train_sac.parse_args, ["--out", str(out)]),
                         (collect_demos.parse_args, ["--root", str(out)])):
        for matcher in ("paper", "paper_verified", "pixel_ncc"):
            with pytest.raises(SystemExit, match=rf"--variant realistic --matcher {matcher}: .*estimates scale "
                                                 rf"\(scale, robust, robust_cascade\); '{matcher}' does not"):
                parse(["--variant", "realistic", "--matcher", matcher, *extra])
        parse(["--variant", "realistic", "--matcher", "scale", *extra])
        parse(["--variant", "default", "--matcher", "paper_verified", *extra])  # 2-axis: any matcher
    assert not out.exists()


def test_evaluate_draws_what_the_registration_compared_on_three_axis_variants_only_and_explains_failures(tmp_path):
    """Held-out 1,000,118 fails under IBVS on the realistic scenes with the scale preset (the realistic recipe's
    robust one finds its half-hidden target): besides the registration picture, its re-run is drawn
    (failed_ibvs_SEED.png) and the matcher explains its matches (explained_ibvs_SEED.png), as the default task's
    paper matcher does. Regression pins: 1,000,118 and 1,000,013 are failures found by evaluate.py's held-out
    runs at commits 3b196fa and faf7494; a task or matcher change that fixes them needs other seeds."""
    import evaluate

    evaluate.main(["--variant", "realistic", "--matcher", "scale", "--controllers", "ibvs", "--episodes", "1", "--seed-offset", "1000118",
                   "--threads", "1", "--out", str(tmp_path / "realistic")])
    realistic = tmp_path / "realistic"
    registration = read_png(realistic / "registration_ibvs.png")  # first, first relocalised (if any), last step
    assert any(is_figure(registration, 10, 2.6 * n) for n in (2, 3))
    failed = read_png(realistic / "failed_ibvs_1000118.png")  # the template, 6 frames, a relocalised one if any
    assert any(is_figure(failed, 2.3 * n, 2.6) for n in (7, 8))
    explained = read_png(realistic / "explained_ibvs_1000118.png")  # the first lost step (step 0) and the last
    assert is_figure(explained, 7.2, 3.3 * 2, dpi=90)
    # default held-out 1,000,013: IBVS fails (a look-alike), the expert after it does not
    evaluate.main(["--controllers", "ibvs", "expert", "--episodes", "1", "--seed-offset", "1000013", "--threads", "1",
                   "--out", str(tmp_path / "default")])
    drawn = {path.name for path in (tmp_path / "default").glob("*.png")}
    assert {"strip_ibvs.png", "strip_expert.png", "failed_ibvs_1000013.png", "explained_ibvs_1000013.png"} <= drawn
    # servo strips: the template and 6 frames, a failure's with its first lost step if that is not among them
    for strip, panels in (("strip_ibvs.png", (7,)), ("strip_expert.png", (7,)), ("failed_ibvs_1000013.png", (7, 8))):
        assert any(is_figure(read_png(tmp_path / "default" / strip), 2.3 * n, 2.6) for n in panels), strip
    assert not any(name.startswith("registration_") for name in drawn)  # a 2-axis state registers nothing
    assert not any(name.startswith("explained_expert") for name in drawn)  # and the expert did not fail


def test_a_failed_episode_replays_step_for_step_with_its_images_and_its_lost_steps():
    """The evaluation records no images but the first episode's; a failed one is run again for its pictures.
    IBVS on held-out 1,000,118 with the scale preset (its target starts hidden under a clutter object, so the match
    is elsewhere from the first frame) replays action for action on the same env, now with one image per step and
    the reset."""
    from pipeline.evaluation import evaluate, lost_steps, make_controller, replay_recorded, replays
    from pipeline.servo_env import make_servo_env

    env = make_servo_env("scale", variant="realistic", max_episode_steps=40)  # lost from step 0: 40 steps show it
    try:
        _, [episode] = evaluate(env, make_controller("ibvs", env), 1, 1_000_118)
        replay = replay_recorded(env, make_controller("ibvs", env), episode)
    finally:
        env.close()
    assert not episode.success and not episode.images and replays(episode, replay)
    np.testing.assert_array_equal(np.stack(replay.actions), np.stack(episode.actions))
    assert len(replay.images) == len(replay.true_px) == len(replay.matched_px) == replay.length + 1
    lost = lost_steps(replay, 12.8)
    assert lost[0] == 0 and lost == lost_steps(replay, 100.0)  # never within 100 px of the target
    shorter = dataclasses.replace(replay, length=replay.length - 1)
    assert not replays(episode, shorter)


def test_summaries_count_flagged_steps_only_where_they_were_reported():
    """Relocalised and escalated steps (``rollout.STEP_FLAGS``) are counted apart, each only over the
    episodes whose observations carried it."""
    from pipeline.rollout import Episode, summarize

    on = [Episode(seed=0, length=10, relocalised_steps=4, escalated_steps=10),
          Episode(seed=1, length=30, relocalised_steps=0, escalated_steps=5), Episode(seed=2, length=60)]
    summary = summarize(on)
    assert summary["relocalised_step_share"] == pytest.approx(0.1) and summary["episodes_relocalised"] == 1
    assert summary["escalated_step_share"] == pytest.approx(15 / 40) and summary["episodes_escalated"] == 2
    assert on[0].metrics()["relocalised_steps"] == 4 and on[1].metrics()["escalated_steps"] == 5
    off = [Episode(seed=0, length=10)]
    assert not {"relocalised_step_share", "escalated_step_share"} & set(summarize(off))
    assert not {"relocalised_steps", "escalated_steps"} & set(off[0].metrics())
