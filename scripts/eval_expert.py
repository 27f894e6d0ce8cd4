"""Measure the mink expert on seeded UR5eVisualServo-v1 episodes.

    python scripts/eval_expert.py --episodes 200 [--variant realistic] [--axes 3] [--noise 0.0]

Prints the success rate, the median final pixel error, the median final |height error| and the
median first step at which the task's goal condition (``within_threshold``: true error below
E_THRESH * 128 px, and on ``realistic`` also the height within HEIGHT_TOL) first held; the
last line is the same as JSON.
"""

import argparse
import json
import time

import _runtime_env  # noqa: F401  (before torch)

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import tasks
from pipeline.expert import MinkExpert, inject_noise
from tasks.visual_servo import CONTROL_MODES, VARIANTS


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0, help="episode i uses seed + i")
    parser.add_argument("--variant", choices=VARIANTS, default="default")
    parser.add_argument("--axes", type=int, choices=(2, 3), default=None,
                        help="action axes (default: the variant's, 2 on default, 3 on realistic)")
    parser.add_argument("--noise", type=float, default=0.0, help="DART noise std on the executed action")
    args = parser.parse_args()

    control_mode = CONTROL_MODES[args.variant] if args.axes is None else ("pd_tool_vel", "pd_tool_vel_z")[args.axes - 2]
    env = gym.make(tasks.ENV_ID, variant=args.variant, control_mode=control_mode)
    axes = env.action_space.shape[0]
    expert = MinkExpert.from_env(env)
    rng = np.random.default_rng(args.seed)
    successes, final_px, final_height, first_step, lengths = [], [], [], [], []
    start, steps = time.time(), 0
    for i in tqdm(range(args.episodes), unit="episode"):
        obs, _ = env.reset(seed=args.seed + i)
        first = None
        for t in range(1, env.unwrapped.HORIZON + 1):
            obs, _, terminated, truncated, info = env.step(inject_noise(expert(obs), args.noise, rng))
            steps += 1
            if first is None and bool(info["within_threshold"][0]):
                first = t
            if bool(terminated[0] or truncated[0]):
                break
        successes.append(bool(info["success"][0]))
        final_px.append(float(info["px_error"][0]))
        final_height.append(abs(float(info["height_error"][0])))
        first_step.append(np.nan if first is None else first)
        lengths.append(t)
        if not successes[-1]:
            tqdm.write(f"seed {args.seed + i}: failed, final error {final_px[-1]:.2f} px, "
                  f"height error {100 * final_height[-1]:.2f} cm after {t} steps")
    summary = dict(variant=args.variant, episodes=args.episodes, axes=axes, noise=args.noise,
                   success_rate=round(float(np.mean(successes)), 4),
                   median_final_px_error=round(float(np.median(final_px)), 3), max_final_px_error=round(float(np.max(final_px)), 3),
                   median_final_height_error_cm=round(100 * float(np.median(final_height)), 3),
                   max_final_height_error_cm=round(100 * float(np.max(final_height)), 3),
                   median_steps_to_threshold=float(np.nanmedian(first_step)), median_length=float(np.median(lengths)),
                   env_steps_per_s=round(steps / (time.time() - start), 1))
    print(f"{args.episodes} episodes, {args.variant}, {axes} axes, noise {args.noise}: success {summary['success_rate']:.3f}, "
          f"median final error {summary['median_final_px_error']:.3f} px (max {summary['max_final_px_error']:.3f}), "
          f"median final height error {summary['median_final_height_error_cm']:.3f} cm, "
          f"median steps to threshold {summary['median_steps_to_threshold']:.1f}, median length {summary['median_length']:.1f}, "
          f"{summary['env_steps_per_s']:.1f} env steps/s")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
