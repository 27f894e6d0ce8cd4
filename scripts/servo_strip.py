"""Run one servo episode with the classic proportional controller on the simulator's true error
and save a PNG strip (and an MP4) of the wrist camera with the target and desired point marked.

    python scripts/servo_strip.py --seed 0 --out reports/servo_strip

Last printed line: JSON with the file paths and the episode's metrics.
"""

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import _runtime_env  # (before torch)

import gymnasium as gym  # noqa: E402
import imageio.v2 as imageio  # noqa: E402

import tasks  # noqa: E402
from pipeline.rollout import proportional_policy, run_episode  # noqa: E402
from pipeline.viz import pick_frames, save_servo_strip  # noqa: E402
from tasks.ur5e import WRIST_CAMERA_SIZE  # noqa: E402


@dataclass
class StripArgs:
    seed: int = 0
    """Episode seed."""
    gain: float = 10.0
    """Proportional gain (action per normalised error)."""
    variant: tasks.Variant = "default"
    """Task variant."""
    out: Path = Path("reports/servo_strip")
    """Output directory (PNG strip, MP4, config.json)."""
    verbose: bool = False
    """Let third-party warnings and logs through."""


def main(argv=None) -> dict:
    args = _runtime_env.parse_cli(StripArgs, __file__, args=argv, description=__doc__)
    env = gym.make(tasks.ENV_ID, variant=args.variant)
    episode = run_episode(env, proportional_policy(args.gain), seed=args.seed, record=True)
    env.close()
    args.out.mkdir(parents=True, exist_ok=True)
    idx = pick_frames(len(episode.images))
    strip = save_servo_strip(args.out / f"servo_seed{args.seed}.png", [episode.images[i] for i in idx], idx,
                             episode.template, (WRIST_CAMERA_SIZE / 2, WRIST_CAMERA_SIZE / 2),
                             [episode.true_px[i] for i in idx], title=f"P control on the true error, seed {args.seed}")
    video = args.out / f"servo_seed{args.seed}.mp4"
    imageio.mimwrite(video, episode.images, fps=10, macro_block_size=1)
    (args.out / "config.json").write_text(json.dumps(asdict(args), default=str, indent=2))
    result = dict(strip=str(strip), video=str(video), **episode.metrics())
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
