"""Save a grid of sample scenes of UR5eVisualServo-v1 as a PNG, to look at what a variant renders.

    python scripts/scene_samples.py --variant realistic --episodes 6 --out reports/realistic_samples.png

One row per seeded episode: the goal image (template phase), the 32x32 template (enlarged), the
first servo-phase frame, and that frame with the target's true pixels tinted green and its
projected centre marked. Titles give the start height, the occluder cover and the object kinds.
The config is written next to the PNG (``.json``).
"""

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import _runtime_env  # (before torch)

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import tasks  # noqa: E402
from tasks.realistic_scene import REALISTIC_KINDS  # noqa: E402
from tasks.visual_servo import OBJECT_KINDS, REALISTIC_SCENE_VARIANTS  # noqa: E402


@dataclass
class SampleArgs:
    variant: tasks.Variant = "realistic"
    """Task variant to render."""
    episodes: int = 6
    """Rows (seeded episodes); row i uses seed + i."""
    seed: int = 0
    """Seed of the first row."""
    out: Path = Path("reports/realistic_samples.png")
    """PNG to write (the config goes next to it as .json)."""
    verbose: bool = False
    """Let third-party warnings and logs through."""


def main():
    args = _runtime_env.parse_cli(SampleArgs, __file__, description=__doc__)
    if args.episodes < 1:
        raise SystemExit("scene_samples: --episodes must be >= 1")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    realistic = args.variant in REALISTIC_SCENE_VARIANTS
    kinds = REALISTIC_KINDS if realistic else OBJECT_KINDS

    env = gym.make(tasks.ENV_ID, variant=args.variant, obs_mode="rgb+segmentation")
    fig, axes = plt.subplots(args.episodes, 4, figsize=(12, 3.1 * args.episodes), squeeze=False)
    for row, seed in enumerate(tqdm(range(args.seed, args.seed + args.episodes), unit="episode")):
        obs, _ = env.reset(seed=seed)
        extra = obs["extra"]
        frame = obs["sensor_data"]["wrist"]["rgb"][0].numpy()
        mask = obs["sensor_data"]["wrist"]["segmentation"][0, ..., 0].numpy() == int(extra["target_seg_id"][0])
        marked = frame.copy()
        marked[mask] = (0.5 * marked[mask] + [0, 127, 0]).astype(np.uint8)
        u, v = extra["target_pixel"][0].numpy()
        names = ", ".join(kinds[k] for k in extra["object_kinds"][0].tolist())
        if realistic:
            detail = (f"start {float(extra['start_height'][0]):.3f} m, "
                      f"occluder cover {float(extra['occluder_cover'][0]):.2f}")
        else:
            detail = "start 0.300 m"
        if "camera_mount" in extra:
            psi, tilt, _, focal = extra["camera_mount"][0].tolist()
            detail += f", psi {psi:.0f} deg, tilt {tilt:.1f} deg, focal x{focal:.2f}"
        panels = [(extra["goal_image"][0].numpy(), f"seed {seed}: goal image"), (extra["template"][0].numpy(), "template"),
                  (frame, detail), (marked, f"target first: {names}")]
        for ax, (image, title) in zip(axes[row], panels):
            ax.imshow(image, interpolation="nearest")
            ax.set_title(title, fontsize=8)
            ax.axis("off")
        axes[row, 3].plot([u], [v], "m+", markersize=10)
    env.close()
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    args.out.with_suffix(".json").write_text(json.dumps(asdict(args), default=str, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
