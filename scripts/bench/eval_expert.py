"""Measure the mink expert on seeded UR5eVisualServo-v1 episodes (the raw task: no matcher).

    python scripts/bench/eval_expert.py --episodes 200 [--variant realistic] [--control-mode pd_tool_vel_z] [--noise 0.0]
    python scripts/bench/eval_expert.py --variant uncalibrated --probe-steps 2     # the expert that probes first

Prints the success rate, the median final pixel error, the median final |height error| and the
median first step at which the task's goal condition (``within_threshold``: true error below
E_THRESH * 128 px, and on ``realistic`` also the height within HEIGHT_TOL) first held; the
last line is the same as JSON.
"""

import json
import time
from dataclasses import dataclass
from typing import Literal

import _paths  # noqa: F401,E402  (scripts/ on sys.path)
import _runtime_env  # (before torch)

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import tasks  # noqa: E402
from pipeline.data.collect import DartDemonstrator  # noqa: E402
from pipeline.demonstrators import ExpertDemonstrator  # noqa: E402
from pipeline.expert import MinkExpert  # noqa: E402
from pipeline.rollout import run_episodes, summarize  # noqa: E402


@dataclass
class ExpertArgs:
    episodes: int = 200
    """Episodes to run (episode i uses seed + i)."""
    seed: int = 0
    """Seed of the first episode."""
    variant: tasks.Variant = "default"
    """Task variant."""
    control_mode: Literal["pd_tool_vel", "pd_tool_vel_z"] | None = None
    """Action space (None: the variant's; 2 axes on default, 3 on realistic)."""
    noise: float = 0.0
    """DART noise std on the executed action (normalised action units)."""
    probe_steps: int = 0
    """Probe steps before servoing (``collect_demos.py --probe-steps``; uncalibrated variants)."""
    verbose: bool = False
    """Let third-party warnings and logs through."""


def main(argv=None) -> dict:
    args = _runtime_env.parse_cli(ExpertArgs, __file__, args=argv, description=__doc__)
    env = gym.make(tasks.ENV_ID, variant=args.variant, control_mode=args.control_mode)
    height_error = {}

    def keep_height(step):
        height_error[step.episode.seed] = abs(float(step.info["height_error"][step.env_index]))

    start = time.time()
    seeds = [args.seed + i for i in range(args.episodes)]
    episodes = []
    expert = DartDemonstrator(ExpertDemonstrator(MinkExpert.from_env(env)), args.noise, env.unwrapped.num_envs,
                              args.probe_steps)
    for episode in tqdm(run_episodes(env, expert, seeds, on_step=keep_height),
                        total=len(seeds), unit="episode"):
        episodes.append(episode)
        if not episode.success:
            tqdm.write(f"seed {episode.seed}: failed, final error {episode.final_px_error:.2f} px, height error "
                       f"{100 * height_error[episode.seed]:.2f} cm after {episode.length} steps")
    seconds = time.time() - start
    env.close()
    heights = [height_error[e.seed] for e in episodes]
    summary = dict(variant=args.variant, axes=env.action_space.shape[-1], noise=args.noise,
                   probe_steps=args.probe_steps, **summarize(episodes),
                   max_final_px_error=round(max(e.final_px_error for e in episodes), 3),
                   median_final_height_error_cm=round(100 * float(np.median(heights)), 3),
                   max_final_height_error_cm=round(100 * float(np.max(heights)), 3),
                   env_steps_per_s=round(sum(e.length for e in episodes) / seconds, 1))
    print(f"{args.episodes} episodes, {args.variant}, noise {args.noise}: success {summary['success_rate']:.3f}, "
          f"median final error {summary['median_final_px_error']:.3f} px (max {summary['max_final_px_error']:.3f}), "
          f"median final height error {summary['median_final_height_error_cm']:.3f} cm, "
          f"median steps to threshold {summary['median_steps_to_threshold']}, {summary['env_steps_per_s']} env steps/s")
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
