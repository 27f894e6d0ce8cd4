"""ACT, trained with lerobot-train on our demos, evaluated in our env through both entry points.

    python scripts/bench/lerobot_act.py --demos datasets/default_demos --out reports/lerobot_act

1. A copy of the demos with the wrist and goal images resized to ``--image-size`` px
   (``pipeline.lerobot_env.resize_image``, as the env and ``evaluate.py`` resize them), since ResNet-18
   on 256-px images is too slow to train on a CPU; every other column as recorded.
2. Per arm, ``lerobot-train --policy.type=act`` on it (``--steps``, the backbone from scratch:
   no ImageNet weights can be fetched here): ``state`` = lerobot's default inputs (wrist image,
   goal image, matcher state ``observation.state``; no privileged column, ``truth.state`` is not an
   input); ``images`` = the two images only (``--policy.input_features``).
3. Per arm, ``scripts/evaluate.py --checkpoint ARM=.../pretrained_model --controllers checkpoint``
   on ``--episodes`` held-out seeds (its strip and action-trace PNGs land in OUT/eval_ARM), and for
   the arms in ``--lerobot-eval-arms`` lerobot's own ``eval_policy`` on the same seeds
   (``pipeline.lerobot_env.evaluation``), episode by episode side by side.

Needs the ``train`` extra (``requirements/lock-train.txt``: accelerate). Last printed line: one JSON
object (per arm: steps, training wall-clock, success, px, and lerobot's success on the same seeds).
"""

import json
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import _paths  # noqa: F401,E402  (scripts/ on sys.path)
import _runtime_env  # noqa: E402  (before torch)

import numpy as np  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402
from tqdm import tqdm  # noqa: E402

from pipeline.data import GOAL_IMAGE_KEY, IMAGE_KEY, require_intact, servo_features  # noqa: E402
from pipeline.data.schema import ROBOT_TYPE  # noqa: E402
from pipeline.data.validate import RUNS_LOG  # noqa: E402
from pipeline.evaluation import EVAL_SEED_OFFSET  # noqa: E402
from pipeline.lerobot_env import resize_image  # noqa: E402
from pipeline.lerobot_env.evaluation import lerobot_eval  # noqa: E402

SCRIPTS = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ARMS = ("state", "images")


@dataclass
class ActArgs:
    demos: Path = Path("datasets/default_demos")
    """Schema-2 demos of the default variant (scripts/collect_demos.py)."""
    out: Path = Path("reports/lerobot_act")
    """Output directory (the resized copy, the lerobot-train runs, the evaluations)."""
    image_size: int = 64
    """Side of the images ACT is trained and run on (px)."""
    steps: int = 2000
    """lerobot-train steps per arm (at most)."""
    train_minutes: float | None = None
    """Stop an arm's training after this many minutes and use its last checkpoint (None: all --steps)."""
    save_freq: int = 50
    """Checkpoint every this many steps (what a stopped training keeps)."""
    batch_size: int = 16
    arms: tuple[str, ...] = ARMS
    """Arms to train and evaluate: state (images + matcher state), images (images only)."""
    episodes: int = 100
    """Held-out episodes per arm (seeds from --seed-offset)."""
    lerobot_eval_arms: tuple[str, ...] = ("state",)
    """Arms also evaluated by lerobot's eval_policy on the same seeds."""
    seed_offset: int = EVAL_SEED_OFFSET
    act: tuple[str, ...] = ("--policy.chunk_size=10", "--policy.n_action_steps=1", "--policy.dim_model=256",
                            "--policy.dim_feedforward=1024", "--policy.n_encoder_layers=2",
                            "--policy.n_vae_encoder_layers=2", "--policy.optimizer_lr=1e-4",
                            "--policy.optimizer_lr_backbone=1e-4")
    """ACT settings passed to lerobot-train (a smaller transformer than lerobot's default, for a CPU)."""


def resized_copy(source: Path, target: Path, size: int) -> Path:
    """``source`` (schema 2) with both images resized to ``size`` px, written to ``target`` (replaced)."""
    require_intact(source)
    dataset = LeRobotDataset(f"local/{source.name}", root=source)
    features = dataset.meta.features
    state_names = features["observation.state"]["names"]
    shutil.rmtree(target, ignore_errors=True)
    copy = LeRobotDataset.create(f"local/{target.name}", fps=dataset.fps, root=target, robot_type=ROBOT_TYPE,
                                 features=servo_features(features["action"]["shape"][0], state_names, size),
                                 use_videos=True)
    columns = [k for k in servo_features() if k in features and features[k]["dtype"] not in ("video", "image")]
    for index in tqdm(range(len(dataset)), desc=f"resizing to {size} px", unit="frame"):
        item = dataset[index]
        frame = {key: resize_image((item[key].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8), size)
                 for key in (IMAGE_KEY, GOAL_IMAGE_KEY)}
        frame |= {key: item[key].numpy().astype(features[key]["dtype"]).reshape(features[key]["shape"])
                  for key in columns}
        copy.add_frame(frame | {"task": item["task"]})
        if index + 1 == len(dataset) or int(dataset[index + 1]["episode_index"]) != int(item["episode_index"]):
            copy.save_episode()
    copy.finalize()
    shutil.copy(source / RUNS_LOG, target / RUNS_LOG)
    return target


def reuse_copy(copy: Path, source: Path) -> bool:
    """Whether ``copy`` is a complete resized copy of ``source`` (as many frames), made by an earlier run."""
    return (copy / RUNS_LOG).is_file() and (json.loads((copy / "meta" / "info.json").read_text())["total_frames"]
                                            == json.loads((source / "meta" / "info.json").read_text())["total_frames"])


def train(arm: str, data: Path, args: ActArgs) -> tuple[Path, int, float]:
    """lerobot-train one arm, stopped after ``--train-minutes``; (its last pretrained_model folder, the
    steps it holds, wall-clock s)."""
    run = args.out / f"train_{arm}"
    shutil.rmtree(run, ignore_errors=True)
    inputs = []
    if arm == "images":
        image = {"type": "VISUAL", "shape": [3, args.image_size, args.image_size]}
        inputs = [f"--policy.input_features={json.dumps({IMAGE_KEY: image, GOAL_IMAGE_KEY: image})}"]
    command = [str(BIN / "lerobot-train"), f"--dataset.repo_id=local/{data.name}", f"--dataset.root={data}",
               "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false",
               "--policy.pretrained_backbone_weights=null", *args.act, *inputs, f"--steps={args.steps}",
               f"--batch_size={args.batch_size}", "--num_workers=0", f"--save_freq={args.save_freq}", "--log_freq=10",
               "--wandb.enable=false", f"--output_dir={run}", "--seed=0"]
    start = time.perf_counter()
    with open(args.out / f"train_{arm}.log", "w") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
        try:
            process.wait(timeout=None if args.train_minutes is None else 60 * args.train_minutes)
        except subprocess.TimeoutExpired:
            process.terminate()
            process.wait()
    last = run / "checkpoints" / "last"
    if not (last / "pretrained_model").is_dir():
        sys.exit(f"lerobot_act: {arm}: lerobot-train saved no checkpoint (see {args.out / f'train_{arm}.log'})")
    steps = json.loads((last / "training_state" / "training_step.json").read_text())["step"]
    return last / "pretrained_model", steps, time.perf_counter() - start


def evaluate_py(arm: str, policy: Path, args: ActArgs) -> dict:
    """scripts/evaluate.py on ``policy``; its summary plus per-seed success (episodes.csv)."""
    out = args.out / f"eval_{arm}"
    command = [sys.executable, str(SCRIPTS / "evaluate.py"), "--checkpoint", f"{arm}={policy}",
               "--controllers", "checkpoint", "--episodes", str(args.episodes), "--seed-offset",
               str(args.seed_offset), "--explain-failures", "1", "--out", str(out)]
    lines = subprocess.run(command, check=True, capture_output=True, text=True).stdout.strip().splitlines()
    summary = json.loads(lines[-1])[arm]
    rows = [line.split(",") for line in (out / "episodes.csv").read_text().splitlines()]
    header = rows[0]
    summary["successes"] = {int(r[header.index("seed")]): r[header.index("success")] == "True" for r in rows[1:]}
    return summary


def main(argv=None) -> dict:
    args = _runtime_env.parse_cli(ActArgs, __file__, args=argv, description=__doc__)
    unknown = sorted(set(args.arms) - set(ARMS))
    if unknown:
        sys.exit(f"lerobot_act: unknown arms {unknown}; choose from {ARMS}")
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    data = args.out / f"{args.demos.name}_{args.image_size}px"
    if not reuse_copy(data, args.demos):
        resized_copy(args.demos, data, args.image_size)
    result = dict(demos=str(args.demos), image_size=args.image_size, max_steps=args.steps, batch_size=args.batch_size,
                  act=list(args.act), copy_s=round(time.perf_counter() - start, 1), arms={})
    for arm in args.arms:
        policy, steps, train_s = train(arm, data, args)
        ours = evaluate_py(arm, policy, args)
        row = dict(policy=str(policy), steps=steps, train_s=round(train_s, 1), episodes=ours["episodes"],
                   success_rate=ours["success_rate"], median_final_px_error=ours["median_final_px_error"],
                   median_steps_to_threshold=ours["median_steps_to_threshold"])
        if arm in args.lerobot_eval_arms:
            theirs = lerobot_eval(policy, args.episodes, args.seed_offset, image_size=args.image_size)
            row["lerobot_eval"] = {k: v for k, v in theirs.items() if k != "lerobot_successes"}
            row["same_success_per_seed"] = theirs["lerobot_successes"] == ours["successes"]
        result["arms"][arm] = row
        print(json.dumps({arm: row}))
    (args.out / "result.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
