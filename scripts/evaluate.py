"""Evaluate controllers on held-out seeds of UR5eVisualServo-v1 (matcher state, CPU).

    python scripts/evaluate.py --checkpoint runs/default_warm_seed0/agent.pt          # + expert, ibvs, random
    python scripts/evaluate.py --checkpoint bc=runs/default_warm_seed0/agent_bc.pt sac=runs/default_warm_seed0/agent.pt
    python scripts/evaluate.py --variant realistic --checkpoint bc=runs/realistic_warm_seed0/agent_bc.pt \
        sac=runs/realistic_warm_seed0/agent.pt
    python scripts/evaluate.py --controllers expert ibvs --episodes 50 --out reports/eval
    python scripts/evaluate.py --checkpoint bc=RUN/agent_bc.pt sac=RUN/agent.pt --controllers checkpoint --trim
    python scripts/evaluate.py --variant uncalibrated --controllers expert ibvs broyden --by-psi
    python scripts/evaluate.py --checkpoint act=outputs/train/act/checkpoints/last/pretrained_model \
        bc=runs/default_warm_seed0/agent_bc.pt --controllers checkpoint expert ibvs   # a lerobot policy beside ours

``--variant X`` applies that variant's recipe (matcher, history, relocalisation; ``pipeline/recipes.py``);
a checkpoint whose run (its ``config.json``) used other settings is refused, naming them.

For each controller: success rate, median final pixel error, median steps to threshold, mean
return; then the final pixel errors side by side (median, quartiles, and the share of episodes
that ended closer to the goal than --reference did on the same seed; default reference: the first
checkpoint, e.g. BC beside BC + SAC). Writes results.json, final_error.json, results.md (both
tables), episodes.csv (one row per controller and episode), a servoing strip per controller
(first episode, the matcher's peak marked; cyan where relocalisation moved it, with its first such
frame included) and an action trace per controller (actions_NAME.png:
its first failed episode, else the first; per axis its action beside the IBVS law's on the same
matcher state, and the true pixel error) to --out, and on 3-axis variants with the goal
registration registration_NAME.png (what the registration compared at the first episode's first,
first relocalised and last steps). Up to --explain-failures failed episodes per controller (not
``random``) are run again with their images recorded: failed_NAME_SEED.png (a servo strip with the
first step whose match was lost) and, for matchers that explain their matches (the deep presets) on
tasks with a goal image, explained_NAME_SEED.png (the look-alikes cut out of the goal picture, the part
of the template that scored the match and the best score near the true target, at that step and the
last). Each re-run costs one more episode.
Prints one JSON line per controller, one with the final-error comparison, the last line being all
summaries together. With ``--by-psi`` (uncalibrated variants) the episodes are also binned by the
camera mount's |psi| (30 deg bins): by_psi.json, by_psi.md and by_psi.png (success rate and median
steps to threshold against |psi|), and the JSON line before the last holds the bins.
"""

import csv
import json
import sys
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Literal

import _runtime_env  # noqa: E402  (before torch)

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from pipeline.evaluation import (CONTROLLERS, EVAL_SEED_OFFSET, by_psi, by_psi_table, controller_factory,  # noqa: E402
                                 evaluate, evaluate_on_ray, final_error_comparison, final_error_table,
                                 make_controller, markdown_table, replay_recorded, save_action_picture,
                                 save_episode_strip, save_failure_pictures)
from pipeline.distributed import connect, with_ray_default  # noqa: E402
from pipeline.lerobot_policy import PRETRAINED_FILES, is_lerobot_checkpoint  # noqa: E402
from pipeline.perception import TemplateMatcher, check_weights, make_matcher  # noqa: E402
from pipeline.perception.config import MatcherPreset, matcher_config  # noqa: E402
from pipeline.perception.goal_registration import GoalRegistration  # noqa: E402
from pipeline.perception.weights import MissingWeightsError  # noqa: E402
from pipeline.recipes import RECIPES, variant_in  # noqa: E402
from pipeline.rl.sac import SACAgent  # noqa: E402
from pipeline.servo_env import make_servo_env  # noqa: E402
from pipeline.servo_state import (DEFAULT_SCALE_SOURCE, SCALE_ACTION_DIM, SCALE_SOURCES, goal_contexts,  # noqa: E402
                                  relocalise_problem, scale_matcher_problem)
from pipeline.viz import save_psi_plot, save_registration_views  # noqa: E402
from tasks import Variant  # noqa: E402
from tasks.visual_servo import CONTROL_MODES, UNCALIBRATED_VARIANTS, variant_action_dim  # noqa: E402
from tasks.ur5e import HOME_CAMERA_HEIGHT  # noqa: E402


@dataclass
class EvalArgs:
    checkpoint: tuple[str, ...] = ()
    """Agents from train_sac.py as [LABEL=]PATH (agent.pt, agent_bc.pt or checkpoint.pt), or lerobot
    policies as [LABEL=]FOLDER (a lerobot-train pretrained_model folder: config.json + model.safetensors;
    needs --num-envs 1); LABEL defaults to the run directory's name."""
    controllers: tuple[Literal[CONTROLLERS], ...] | None = None
    """Controllers to evaluate (default: checkpoint if given, expert, ibvs, random)."""
    episodes: int = 100
    """Held-out episodes per controller."""
    seed_offset: int = EVAL_SEED_OFFSET
    """First held-out seed."""
    matcher: MatcherPreset = RECIPES["default"].matcher
    """Matcher preset producing the state s(t) (must match the checkpoints' training)."""
    variant: Variant = "default"
    """Task variant."""
    history: int = RECIPES["default"].history
    """Past per-step states stacked into the policy state (must match the checkpoints' training)."""
    scale_source: Literal[SCALE_SOURCES] = DEFAULT_SCALE_SOURCE
    """Where the 3-axis state's scale error comes from: the goal-image registration or the matcher's
    own scale estimate (must match the checkpoint's training)."""
    relocalise: int = RECIPES["default"].relocalise
    """3-axis variants with the goal registration: where the match registers weakly on the goal
    image, check the matcher's best K places too and take the best-registered one (0: off)."""
    by_psi: bool = False
    """Also bin the episodes by the camera mount's |psi| (variants uncalibrated and hard)."""
    num_envs: int = 1
    """Parallel envs (CPU: worker processes), or Ray workers with --ray; results do not depend on it."""
    ray: str | None = None
    """Run the episodes on Ray: ``--ray`` alone starts a local instance, ``--ray auto`` or
    ``--ray HOST:PORT`` joins a cluster."""
    trim: bool = False
    """Also evaluate every checkpoint trimmed (label ``LABEL+trim``): its actor fed e + e0, with e0
    its rest point, so that it stops at the goal (pipeline/rl/rest_point.py)."""
    ibvs_gain: float = 10.0
    """Proportional gain of the IBVS law (action per normalised error)."""
    explain_failures: int = 2
    """Failed episodes per controller (not ``random``) run again with their images recorded and drawn:
    failed_NAME_SEED.png, and explained_NAME_SEED.png where the matcher explains its matches (0: none)."""
    reference: str | None = None
    """Label the final pixel errors are compared with (default: the first checkpoint's, else the
    first controller)."""
    out: Path = Path("reports/eval")
    """Output directory: results.json, results.md, strip_<controller>.png, config.json."""
    threads: int = 2
    """Torch CPU threads."""
    verbose: bool = False
    """Let third-party warnings and logs through."""

    @classmethod
    def for_variant(cls, variant: str) -> "EvalArgs":
        """The command line's defaults under ``--variant variant``: its recipe's state settings."""
        recipe = RECIPES[variant]
        return cls(variant=variant, matcher=recipe.matcher, history=recipe.history, relocalise=recipe.relocalise)


STATE_SETTINGS = ("variant", "matcher", "history", "relocalise")
"""What a checkpoint's policy state depends on: its run's (``config.json``) must be this evaluation's."""


def checkpoint_mismatch(path: Path, args: EvalArgs) -> str | None:
    """Why the agent at ``path`` cannot be evaluated under ``args`` (its run's ``config.json`` names
    other state settings), or None (also where the run recorded no config)."""
    config_path = path.parent / "config.json"
    if not config_path.is_file():
        return None
    trained = json.loads(config_path.read_text())
    differing = {k: trained[k] for k in STATE_SETTINGS if k in trained and trained[k] != getattr(args, k)}
    if not differing:
        return None
    return (f"{path} was trained with " + ", ".join(f"{k} {v!r}" for k, v in differing.items())
            + ", this evaluation uses " + ", ".join(f"{k} {getattr(args, k)!r}" for k in differing)
            + ": pass " + " ".join(f"--{k} {v}" for k, v in differing.items()))


def checkpoint_problem(path: Path) -> str | None:
    """Why ``path`` is no state agent evaluate.py can load (truncated, not a checkpoint, a pixel agent), or None."""
    try:
        SACAgent.load(path)
    except Exception as error:  # noqa: BLE001 - a truncated zip, a foreign pickle, a pixel agent, ...
        reason = " ".join(str(error).split())[:200]
        return (f"--checkpoint {path} cannot be loaded as a state agent ({type(error).__name__}: {reason}); "
                "pass a train_sac.py agent.pt, agent_bc.pt or checkpoint.pt")
    return None


def parse_args(argv=None) -> tuple[EvalArgs, dict[str, Path], list[str]]:
    """The arguments, the checkpoints by label and the controllers to run."""
    argv = with_ray_default(sys.argv[1:] if argv is None else argv)
    args = _runtime_env.parse_cli(EvalArgs, __file__, args=argv, default=EvalArgs.for_variant(variant_in(argv)), description=__doc__)
    checkpoints = {}
    for item in args.checkpoint:
        label, _, path = item.rpartition("=")
        path = Path(path)
        if is_lerobot_checkpoint(path):
            if args.trim or args.num_envs != 1 or args.ray is not None:
                sys.exit(f"evaluate: --checkpoint {path} is a lerobot policy, which acts on one local env and "
                         "has no rest point to trim: drop --trim, --ray and --num-envs")
            checkpoints[label or path.parent.name] = path
            continue
        if path.is_dir():
            sys.exit(f"evaluate: --checkpoint {path} is a folder without {' and '.join(PRETRAINED_FILES)}: pass a "
                     "lerobot-train pretrained_model folder or a train_sac.py agent file")
        if not path.is_file():
            sys.exit(f"evaluate: --checkpoint {path} is not a file (train one with scripts/train_sac.py)")
        if (mismatch := checkpoint_mismatch(path, args)) is not None:
            sys.exit(f"evaluate: {mismatch}")
        if (unreadable := checkpoint_problem(path)) is not None:
            sys.exit(f"evaluate: {unreadable}")
        checkpoints[label or path.parent.name] = path
    controllers = list(args.controllers or (["checkpoint"] if checkpoints else []) + ["expert", "ibvs", "random"])
    if "checkpoint" in controllers and not checkpoints:
        sys.exit("evaluate: controller 'checkpoint' needs --checkpoint PATH")
    if args.episodes < 1 or args.num_envs < 1:
        sys.exit("evaluate: --episodes and --num-envs must be >= 1")
    if args.explain_failures < 0:
        sys.exit(f"evaluate: --explain-failures {args.explain_failures}: give a count of episodes, >= 0")
    if args.by_psi and args.variant not in UNCALIBRATED_VARIANTS:
        sys.exit(f"evaluate: --by-psi needs a variant with a drawn camera mount {UNCALIBRATED_VARIANTS}, "
                 f"not {args.variant!r}")
    relocalise = relocalise_problem(variant_action_dim(args.variant), args.scale_source, args.relocalise)
    if relocalise:
        sys.exit(f"evaluate: --variant {args.variant} --relocalise {args.relocalise}: {relocalise}")
    config = matcher_config(args.matcher)
    matcher = scale_matcher_problem(variant_action_dim(args.variant), config.name, config.estimates_scale)
    if matcher:
        sys.exit(f"evaluate: --variant {args.variant} --matcher {args.matcher}: {matcher}")
    try:
        check_weights(args.matcher)
    except MissingWeightsError as error:
        sys.exit(f"evaluate: {error}")
    labels = (list(checkpoints) if "checkpoint" in controllers else [])
    labels += [f"{label}+trim" for label in labels] if args.trim else []
    labels += [c for c in controllers if c != "checkpoint"]
    if args.reference is None:
        args.reference = labels[0]
    elif args.reference not in labels:
        sys.exit(f"evaluate: --reference {args.reference!r} is none of the evaluated labels {labels}")
    return args, checkpoints, controllers


def save_registration_picture(path: Path, episode, matcher: TemplateMatcher) -> Path | None:
    """What the goal registration compared at the recorded ``episode``'s first step, its first
    relocalised one and its last (``viz.save_registration_views``), about the matches the state used
    and the goal image's match by ``matcher`` (the state's); None where the episode has no goal image
    or no window fits."""
    if episode.goal_image is None:
        return None
    goal = torch.from_numpy(episode.goal_image)[None]
    prepared = matcher.prepare_in_context(torch.from_numpy(episode.template)[None], goal_contexts(goal))
    goal_centre = matcher.match_batch(goal, prepared)[0, :2]
    registration = GoalRegistration()
    prepared = registration.prepare(goal)[0]
    moved = [i for i, relocalised in enumerate(episode.relocalised) if relocalised]
    views = []
    for i in sorted({0, *moved[:1], len(episode.images) - 1}):
        curve = registration.curve(torch.from_numpy(episode.images[i]), prepared,
                                   torch.from_numpy(episode.matched_px[i]), goal_centre)
        # the table plane's true log sigma, log(h* / h), where the episode recorded its height error
        truth = float(np.log(HOME_CAMERA_HEIGHT / (HOME_CAMERA_HEIGHT + episode.height_errors[i]))) \
            if episode.height_errors else None
        if curve is not None:
            views.append((f"step {i}" + (" reloc." if i in moved else ""), curve, truth))
    return save_registration_views(path, views, title=f"seed {episode.seed}: the wrist image registered on the goal "
                                                      f"image about the match") if views else None


def main(argv=None) -> dict:
    args, checkpoints, controllers = parse_args(argv)
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    resolved = dict(asdict(args), matcher_config=matcher_config(args.matcher).to_record())
    (args.out / "config.json").write_text(json.dumps(resolved, default=str, indent=2))
    make_env = partial(make_servo_env, args.matcher, variant=args.variant, history=args.history,
                       scale_source=args.scale_source, relocalise=args.relocalise)
    if args.ray is not None:
        connect(args.ray, num_cpus=args.num_envs)
        env = None
    else:
        env = make_env(num_envs=args.num_envs)
    results, episodes_by_name = {}, {}
    # the state's matcher again, once per run, for the registration pictures (3-axis, goal registration)
    pictured = args.scale_source == "goal_registration" and variant_action_dim(args.variant) == SCALE_ACTION_DIM
    picture_matcher = make_matcher(args.matcher) if pictured else None
    replay_env = env  # where failed episodes are run again with images (a one-env copy on Ray)
    explaining = None  # the state's matcher again, built at the first failure, for explained_NAME_SEED.png
    try:
        runs = [(label, "checkpoint", path, False) for label, path in checkpoints.items()
                if "checkpoint" in controllers]
        runs += [(f"{label}+trim", "checkpoint", path, True) for label, _, path, _ in runs] if args.trim else []
        runs += [(name, name, None, False) for name in controllers if name != "checkpoint"]
        for name, controller, checkpoint, trim in runs:
            if env is None:
                summary, episodes = evaluate_on_ray(make_env, controller_factory(controller, checkpoint, args.ibvs_gain,
                                                                                 trim),
                                                    args.episodes, args.num_envs, args.seed_offset, desc=name,
                                                    record_first=True)
            else:
                policy = make_controller(controller, env, checkpoint=checkpoint, ibvs_gain=args.ibvs_gain, trim=trim)
                summary, episodes = evaluate(env, policy, args.episodes, args.seed_offset, desc=name,
                                             record_first=True)
            if CONTROL_MODES[args.variant] == "pd_tool_vel_z":  # the height is servoed too (success: within 1 cm)
                summary["median_final_abs_height_error_cm"] = float(np.median([abs(e.final_height_error_cm)
                                                                               for e in episodes]))
            results[name] = summary
            episodes_by_name[name] = episodes
            first = episodes[0]
            save_episode_strip(args.out / f"strip_{name}.png", first, f"{name}, seed {first.seed}")
            save_action_picture(args.out / f"actions_{name}.png", name, episodes, args.ibvs_gain)
            if picture_matcher is not None:
                save_registration_picture(args.out / f"registration_{name}.png", first, picture_matcher)
            failed = [e for e in episodes if not e.success][:args.explain_failures] if controller != "random" else []
            if failed:
                replay_env = replay_env or make_env(num_envs=1)
                explaining = explaining or picture_matcher or make_matcher(args.matcher)
                replayer = make_controller(controller, replay_env, checkpoint=checkpoint, ibvs_gain=args.ibvs_gain,
                                           trim=trim)
                for episode in tqdm(failed, desc=f"{name}: failed episodes re-run for pictures", unit="episode",
                                    leave=False):
                    save_failure_pictures(args.out, name, episode, replay_recorded(replay_env, replayer, episode),
                                          explaining)
            print(json.dumps({"controller": name, **summary}))
    finally:
        for opened in {id(e): e for e in (env, replay_env) if e is not None}.values():
            opened.close()
    comparison = final_error_comparison(episodes_by_name, args.reference)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    with open(args.out / "episodes.csv", "w", newline="") as f:
        rows = [dict(controller=name, **e.metrics()) for name, eps in episodes_by_name.items() for e in eps]
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    (args.out / "final_error.json").write_text(json.dumps(dict(reference=args.reference, **comparison), indent=2))
    (args.out / "results.md").write_text(markdown_table(results) + "\n" + final_error_table(comparison, args.reference))
    print(json.dumps({"final_px_error": comparison, "reference": args.reference}))
    if args.by_psi:
        bins = {name: by_psi(episodes) for name, episodes in episodes_by_name.items()}
        (args.out / "by_psi.json").write_text(json.dumps(bins, indent=2))
        (args.out / "by_psi.md").write_text(by_psi_table(bins))
        save_psi_plot(args.out / "by_psi.png", bins, title=f"{args.variant}, {args.episodes} held-out episodes "
                      f"from seed {args.seed_offset}")
        print(json.dumps({"by_psi": bins}))
    print(json.dumps(results))
    return results


if __name__ == "__main__":
    main()
