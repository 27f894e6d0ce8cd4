"""train_sac end to end at a tiny size: warm start, online episodes, evaluation, plots, resume."""

import csv
import dataclasses
import json
import re
import shutil
import sys
from pathlib import Path

import pytest
import torch

from pictures import is_figure, read_png

from pipeline.perception import PRESETS

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import collect_demos

from pipeline.evaluation import EVAL_SEED_OFFSET
from pipeline.rl.sac import SACAgent, SACConfig
from pipeline.rl.train import CHECKPOINT, CheckpointError, ResumeMismatchError, TrainConfig, train


def rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("train") / "demos"
    collect_demos.main(["--episodes", "2", "--root", str(root), "--noise", "0.3"])
    return root


def tiny(out: Path, demos: Path, episodes: int) -> TrainConfig:
    return TrainConfig(out=out, bc_warmstart=True, demos=demos, online_episodes=episodes, eval_every=1,
                       eval_episodes=1, final_eval_episodes=1, max_episode_steps=25,
                       sac=SACConfig(bc_steps=200, critic_pretrain_steps=50, utd_ratio=1, batch_size=64,
                                     actor_warmup_updates=0))


def test_tiny_warm_start_run_writes_logs_plots_and_resumes(tmp_path, demos):
    out = tmp_path / "run"
    first = train(tiny(out, demos, 1))
    assert first["online_episodes"] == 1 and "eval_success_rate" in first
    for name in ("return_vs_episodes.png", "alpha_loss_vs_episodes.png", "success_vs_episodes.png"):
        assert is_figure(read_png(out / name), 5, 3.2), name
    assert is_figure(read_png(out / "actions_final_eval.png"), 7, 1.7 * 3 + 0.6)  # x, y and the error
    failed = json.loads((out / "final_eval.json").read_text())["eval_failed_seeds"]
    assert failed == ([] if first["eval_success_rate"] == 1 else [EVAL_SEED_OFFSET])
    assert (out / f"failed_final_eval_{EVAL_SEED_OFFSET}.png").is_file() == bool(failed)  # drawn from its re-run
    if failed:  # a servo strip: the template, 6 frames and the first lost step if that is not among them
        strip = read_png(out / f"failed_final_eval_{EVAL_SEED_OFFSET}.png")
        assert is_figure(strip, 2.3 * 7, 2.6) or is_figure(strip, 2.3 * 8, 2.6)
    episode_rows = rows(out / "train_episodes.csv")
    assert len(episode_rows) == 1 and [int(r["online_episodes"]) for r in rows(out / "eval.csv")] == [0, 1]
    warmstart = json.loads((out / "final_eval.json").read_text())["warmstart"]
    assert warmstart["demo_transitions"] > 10

    resumed = train(tiny(out, demos, 2))
    assert resumed["online_episodes"] == 2
    assert resumed["warmstart"] == warmstart, "resume must not pretrain again"
    again = rows(out / "train_episodes.csv")
    assert [int(r["episode"]) for r in again] == [1, 2] and again[0] == episode_rows[0]
    agent = SACAgent.load(out / "agent.pt")
    assert agent.counters["updates"] >= int(again[-1]["env_steps"])
    assert json.loads((out / "config.json").read_text())["resumes"] == [
        {"online_episodes": 1, "changed": {"online_episodes": [1, 2]}}]

    before = snapshot(out)
    changed = tiny(out, demos, 3)
    changed = dataclasses.replace(changed, matcher="pixel_ncc", sac=dataclasses.replace(changed.sac, utd_ratio=2))
    expected = (f"matcher: run {PRESETS['paper'].to_record()!r}, requested {PRESETS['pixel_ncc'].to_record()!r}\n  "
                "sac.utd_ratio: run 1, requested 2")  # the matchers' full configurations
    with pytest.raises(ResumeMismatchError, match=re.escape(expected)):
        train(changed)
    assert snapshot(out) == before

    damaged = tmp_path / "damaged"
    shutil.copytree(out, damaged)
    data = (damaged / CHECKPOINT).read_bytes()
    (damaged / CHECKPOINT).write_bytes(data[: len(data) // 2])  # what a kill inside torch.save used to leave
    before = snapshot(damaged)
    with pytest.raises(CheckpointError, match="truncated or not a train_sac.py checkpoint"):
        train(tiny(damaged, demos, 3))
    assert snapshot(damaged) == before


def snapshot(directory: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir()) if p.is_file()}


def test_bc_only_run_with_no_online_episodes_evaluates_the_clone(tmp_path, demos):
    out = tmp_path / "bc_only"
    result = train(tiny(out, demos, 0))
    final = json.loads((out / "final_eval.json").read_text())
    assert result["online_episodes"] == 0 and result["eval_success_rate"] == final["eval_success_rate"]
    assert final["eval_failed_seeds"] == ([] if final["eval_success_rate"] == 1 else [EVAL_SEED_OFFSET])
    clone, evaluated = SACAgent.load(out / "agent_bc.pt"), SACAgent.load(out / "agent.pt")
    assert clone.counters["bc_steps"] == 200 and evaluated.counters["updates"] == 0
    for name, weights in clone.actor.state_dict().items():  # the evaluated actor is the clone
        torch.testing.assert_close(evaluated.actor.state_dict()[name], weights, rtol=0, atol=0)
    recorded = json.loads((out / "config.json").read_text())["agent_config"]  # the agent's, as set from the env
    assert recorded == json.loads(json.dumps(dataclasses.asdict(SACAgent.load(out / "agent.pt").cfg)))


def test_warm_start_settings_differ_by_variant_only_where_left_unset(tmp_path):
    """The warm start's settings are the variant's recipe's; a flag changes its own field and leaves the
    recipe's others."""
    import train_sac
    from pipeline.rl.train import WarmStartConfig, warmstart_overrides

    default = warmstart_overrides(WarmStartConfig())
    assert default == dict(bc_weight=2.5, goal_rest_weight=10.0, prior_weight=0.0, previous_action_noise=0.0)
    assert warmstart_overrides(TrainConfig().warmstart) == default
    realistic = warmstart_overrides(TrainConfig.for_variant("realistic").warmstart)
    assert realistic == default | dict(prior_weight=2.5, previous_action_noise=0.5)
    out = ["--out", str(tmp_path / "w")]
    assert warmstart_overrides(train_sac.parse_args(["--variant", "realistic", *out]).warmstart) == realistic
    flagged = warmstart_overrides(train_sac.parse_args(["--variant", "realistic", "--warmstart.prior-weight", "0", *out])
                                  .warmstart)
    assert flagged == realistic | dict(prior_weight=0.0)  # the recipe's previous-action noise stays
    flagged = warmstart_overrides(train_sac.parse_args(["--warmstart.previous-action-noise", "0.2", *out]).warmstart)
    assert flagged == default | dict(previous_action_noise=0.2)
    assert not (tmp_path / "w").exists()


def test_sac_options_that_the_warm_start_sets_are_refused_with_its_own_option(tmp_path, demos):
    import train_sac

    out = tmp_path / "shadowed"
    cfg = dataclasses.replace(tiny(out, demos, 1), sac=SACConfig(prior_weight=1.0, bc_weight=0.5))
    with pytest.raises(ValueError, match="--warmstart.prior-weight") as error:
        train(cfg)
    assert "--warmstart.td3-bc-weight" in str(error.value) and "goal-rest" not in str(error.value)
    assert not out.exists()
    argv = ["--bc-warmstart", "--demos", str(demos), "--out", str(out), "--sac.previous-action-noise", "0.3"]
    with pytest.raises(SystemExit, match="--warmstart.previous-action-noise"):
        train_sac.parse_args(argv)
    assert train_sac.parse_args(argv[:-2]).sac == SACConfig()  # defaults alone pass


def test_demos_of_another_matcher_are_refused_before_anything_is_written(tmp_path, demos):
    """The fixture's demos hold paper-matcher states (the default task's matcher, its configuration in their
    run log); an agent on pixel NCC states would be cloned from another state's actions."""
    import train_sac
    from pipeline.perception import matcher_config
    from pipeline.perception.hierarchical import PART_VERIFICATIONS
    from pipeline.rl.demos import DemoSettingsError, check_demo_settings, recorded_settings

    assert recorded_settings(demos)["matcher"] == PRESETS["paper"].to_record()
    out = tmp_path / "other_matcher"
    with pytest.raises(DemoSettingsError, match="matcher.method 'single_layer' .demos. vs 'pixel_ncc' .agent.*--matcher"):
        train(dataclasses.replace(tiny(out, demos, 1), matcher="pixel_ncc"))
    assert not out.exists()
    default = train_sac.parse_args(["--demos", str(demos)]).matcher
    check_demo_settings(demos, matcher=matcher_config(default).to_record())  # the default passes
    unnamed = tmp_path / "unnamed"  # a run log that leaves the matcher unnamed: recorded before configurations
    unnamed.mkdir()
    (unnamed / "collect_runs.json").write_text(json.dumps([dict(settings=dict(variant="realistic", matcher=None))]))
    with pytest.raises(DemoSettingsError, match=re.escape(f"python scripts/collect_demos.py --variant realistic "
                                                          f"--root {unnamed} --overwrite")):
        check_demo_settings(unnamed, variant="realistic", matcher=PRESETS["scale"].to_record())
    scale = dict(variant="realistic", matcher=PRESETS["scale"].to_record())
    (unnamed / "collect_runs.json").write_text(json.dumps([dict(settings=scale)]))
    check_demo_settings(unnamed, variant="realistic", matcher=PRESETS["scale"].to_record())
    halves = PRESETS["scale"].replace(parts="halves", verification=PART_VERIFICATIONS["halves"])
    with pytest.raises(DemoSettingsError, match=re.escape("matcher.parts 'whole' (demos) vs 'halves' (agent)")):
        check_demo_settings(unnamed, variant="realistic", matcher=halves.to_record())


def test_final_error_comparison_pairs_episodes_by_seed():
    """BC beside BC + SAC: medians per controller and the share of seeds each ended closer on."""
    from pipeline.evaluation import final_error_comparison, final_error_table
    from pipeline.rollout import Episode

    bc = [Episode(seed=s, final_px_error=e) for s, e in zip(range(4), (0.5, 0.4, 0.6, 0.3))]
    sac = [Episode(seed=s, final_px_error=e) for s, e in zip((3, 2, 1, 0), (0.2, 0.7, 0.1, 0.1))]  # other order
    comparison = final_error_comparison({"bc": bc, "sac": sac}, reference="bc")
    assert comparison["bc"]["median_px"] == pytest.approx(0.45) and comparison["bc"]["closer_than_reference"] is None
    assert comparison["sac"]["median_px"] == pytest.approx(0.15)
    assert comparison["sac"]["closer_than_reference"] == pytest.approx(0.75)  # seeds 0, 1, 3 closer; seed 2 not
    table = final_error_table(comparison, "bc")
    assert "| median (px) | 0.45 | 0.15 |" in table and "| episodes ending closer than bc | - | 75% |" in table


def test_evaluate_refuses_a_checkpoint_whose_run_used_another_state_naming_the_flags(tmp_path):
    """A run's config.json names its variant, matcher, history and relocalisation: an evaluation under
    other ones would feed the agent another state, so evaluate.py exits naming them and the flags to pass."""
    import evaluate

    run = tmp_path / "realistic_warm_seed0"
    run.mkdir()
    agent = run / "agent.pt"
    SACAgent(SACConfig(hidden_dim=8)).save(agent)  # parse_args reads the run's config.json and loads the agent
    trained = dict(dataclasses.asdict(TrainConfig.for_variant("realistic", out=run)), matcher_config={})
    (run / "config.json").write_text(json.dumps(trained, default=str))
    out = ["--controllers", "checkpoint", "--out", str(tmp_path / "eval")]
    with pytest.raises(SystemExit, match=re.escape(
            "was trained with variant 'realistic', matcher 'robust', relocalise 8, this evaluation uses variant "
            "'default', matcher 'paper', relocalise 0: pass --variant realistic --matcher robust --relocalise 8")):
        evaluate.parse_args(["--checkpoint", str(agent), *out])
    with pytest.raises(SystemExit, match=re.escape("was trained with matcher 'robust', this evaluation uses matcher "
                                                   "'scale': pass --matcher robust")):
        evaluate.parse_args(["--variant", "realistic", "--matcher", "scale", "--checkpoint", str(agent), *out])
    args, checkpoints, _ = evaluate.parse_args(["--variant", "realistic", "--checkpoint", str(agent), *out])
    assert checkpoints == {run.name: agent} and (args.matcher, args.relocalise) == ("robust", 8)  # the recipe's
    assert not (tmp_path / "eval").exists()
