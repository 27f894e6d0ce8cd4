"""Benchmark UR5eVisualServo-v1 on the CPU backend: steps/s with the 256x256 wrist camera
rendered every step (random actions), reset time, and where a step's time goes.

    python scripts/bench/bench_env.py [--variant default realistic]

Every variant named is measured in the same run, one after the other (compare variants only
within a run). With several variants, ``paired`` then times them again with all envs alive and
their steps (random actions) and resets interleaved, so a change in the machine's load hits
them alike; its ratios against the first variant are the figure to compare on a busy machine.
Last printed line: one JSON object, ``{"variants": {NAME: {...}}, "paired": {...}}``.

The raw-render baseline (SAPIEN update_render + take_picture + read back, the floor for any
env that renders every step) is measured in the same run, so ``step_vs_raw_render`` is a ratio
that survives a noisy machine.
"""

import json
import time
from dataclasses import dataclass

import _paths  # noqa: F401,E402  (scripts/ on sys.path)
import _runtime_env  # (before torch)

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import tasks  # noqa: E402


def timed(fn, repeats: int) -> float:
    """Median seconds per call of ``fn`` over ``repeats`` calls."""
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return float(np.median(samples))


def bench_variant(variant: str, args) -> dict:
    """Steps/s, reset time and a step's breakdown for one variant (see the module docstring)."""
    env = gym.make(tasks.ENV_ID, variant=variant)
    base = env.unwrapped
    rng = np.random.default_rng(args.seed)
    env.reset(seed=args.seed)
    env.action_space.seed(args.seed)
    zero = np.zeros(env.action_space.shape, np.float32)

    def random_step():
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated.any() or truncated.any():
            env.reset(seed=int(rng.integers(1 << 30)))

    for _ in range(20):
        random_step()
    t0 = time.perf_counter()
    resets_during = 0
    for _ in range(args.steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated.any() or truncated.any():
            resets_during += 1
            env.reset(seed=int(rng.integers(1 << 30)))
    loop_s = time.perf_counter() - t0

    seeds = iter(rng.integers(1 << 30, size=args.resets).tolist())
    reset_s = timed(lambda: env.reset(seed=next(seeds)), args.resets)
    step_s = timed(lambda: env.step(zero), 100)

    # Breakdown of one step: controller (IK), physics substeps, rendering, everything else.
    action = torch.zeros(1, env.action_space.shape[0])
    controller_s = timed(lambda: base.agent.set_action(action), 100)
    physics_s = timed(lambda: [base.scene.step() for _ in range(base._sim_steps_per_control)], 100)
    render_s = timed(lambda: base._get_obs_sensor_data(), 100)
    camera = base.scene.sensors["wrist"].camera

    def raw_render():
        base.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        camera.take_picture()
        camera.get_picture("Color")

    raw_render_s = timed(raw_render, 100)
    env.close()
    return dict(
        env_steps_per_s=round(args.steps / loop_s, 1),
        episodes_reset_during_loop=resets_during,
        reset_s=round(reset_s, 4),
        step_ms=round(1e3 * step_s, 2),
        breakdown_ms=dict(
            controller_ik=round(1e3 * controller_s, 2),
            physics=round(1e3 * physics_s, 2),
            render_and_readback=round(1e3 * render_s, 2),
            other=round(1e3 * (step_s - controller_s - physics_s - render_s), 2),
        ),
        raw_render_ms=round(1e3 * raw_render_s, 2),
        step_vs_raw_render=round(step_s / raw_render_s, 2),
        sim_steps_per_control=base._sim_steps_per_control,
    )


def paired(variants: list[str], args, rounds: int = 300, reset_every: int = 30) -> dict:
    """Median step and reset time per variant with the variants' steps interleaved (see the docstring)."""
    envs = {v: gym.make(tasks.ENV_ID, variant=v) for v in variants}
    rng = np.random.default_rng(args.seed)
    step_s, reset_s = {v: [] for v in variants}, {v: [] for v in variants}
    for env in envs.values():
        env.reset(seed=args.seed)
        env.action_space.seed(args.seed)
    for t in range(rounds):
        seed = int(rng.integers(1 << 30))
        for v, env in envs.items():
            action = env.action_space.sample()
            t0 = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(action)
            step_s[v].append(time.perf_counter() - t0)
            if terminated.any() or truncated.any() or t % reset_every == reset_every - 1:
                t0 = time.perf_counter()
                env.reset(seed=seed)
                reset_s[v].append(time.perf_counter() - t0)
    for env in envs.values():
        env.close()
    result = {v: dict(step_ms=round(1e3 * float(np.median(step_s[v])), 2), reset_s=round(float(np.median(reset_s[v])), 4))
              for v in variants}
    first = variants[0]
    for v in variants[1:]:
        result[f"{v}_over_{first}"] = dict(step=round(result[v]["step_ms"] / result[first]["step_ms"], 3),
                                           reset=round(result[v]["reset_s"] / result[first]["reset_s"], 3))
    return result


@dataclass
class BenchArgs:
    variant: tuple[tasks.Variant, ...] = ("default",)
    """Task variant(s) to measure, in this order, in one run."""
    steps: int = 400
    """Env steps to time per variant."""
    resets: int = 10
    """Resets to time per variant."""
    seed: int = 0
    """Seed of the first episode."""
    threads: int = 2
    """Torch CPU threads."""
    verbose: bool = False
    """Let third-party warnings and logs through."""


def main(argv=None):
    args = _runtime_env.parse_cli(BenchArgs, __file__, args=argv, description=__doc__)
    torch.set_num_threads(args.threads)
    results = {}
    for variant in args.variant:
        results[variant] = bench_variant(variant, args)
        print(variant, json.dumps(results[variant]), flush=True)
    summary = dict(variants=results, steps=args.steps, threads=args.threads)
    if len(args.variant) > 1:
        summary["paired"] = paired(args.variant, args)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
