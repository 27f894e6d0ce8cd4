"""Cost of the pixel agent against the matcher-state agent, in one process, interleaved.

    python scripts/bench/bench_pixels.py --image-sizes 64 84 --rounds 5 --updates 10 --threads 1

Per learner, ms per ``update()`` (median over rounds; the learners take turns each round so that
load from other processes hits them alike): the state agent at the project's defaults (UTD 4,
batch 256) and at the pixel arm's UTD / batch, and the pixel agent at each image size (with the
default strided encoder and, with ``--drq-encoder``, DrQ's own 4-layer one; with
``--equal-settings`` also at the state agent's UTD 4, batch 256). Per env step, the
env-side cost of each observation: the matcher on one 256 px frame (the ``paper`` preset, template
prepared) for the state agent; downsampling the wrist frame plus the encoder forward for the pixel
agent's action. Buffers are random (timing only). Prints one JSON line.
"""

import json
import statistics
import time
from dataclasses import dataclass

import _paths  # noqa: F401,E402  (scripts/ on sys.path)
import _runtime_env  # (before torch)

import torch  # noqa: E402

from pipeline.perception import DEFAULT_MATCHER, make_matcher  # noqa: E402  (the paper preset)
from pipeline.pixel_state import downsample  # noqa: E402
from pipeline.rl.buffer import ReplayBuffer  # noqa: E402
from pipeline.rl.drq import PIXEL_CHANNELS, PixelConfig, PixelSACAgent  # noqa: E402
from pipeline.rl.sac import SACAgent, SACConfig  # noqa: E402

STATE_DIM, ACTION_DIM, TRANSITIONS = 4, 2, 2000


@dataclass
class BenchArgs:
    image_sizes: tuple[int, ...] = (64, 84)
    """Pixel agent input sizes to time."""
    utd_ratio: int = 1
    """UTD of the pixel agents (and of the second state row)."""
    batch_size: int = 128
    """Batch of the pixel agents (and of the second state row)."""
    drq_encoder: bool = True
    """Also time DrQ's encoder (strides 2, 1, 1, 1) at each size."""
    equal_settings: bool = True
    """Also time the pixel agent at the first size with the state agent's UTD 4, batch 256."""
    rounds: int = 5
    """Interleaved rounds; the median round is reported."""
    updates: int = 10
    """Timed updates per learner per round."""
    steps: int = 50
    """Timed env-side preprocessing calls per round."""
    threads: int = 1
    """Torch CPU threads."""


def random_buffer(g: torch.Generator, image_size: int | None) -> ReplayBuffer:
    n, shape = TRANSITIONS, None if image_size is None else (PIXEL_CHANNELS, image_size, image_size)
    buffer = ReplayBuffer(n, STATE_DIM if image_size is None else ACTION_DIM, ACTION_DIM, image_shape=shape)
    obs_dim = STATE_DIM if image_size is None else ACTION_DIM
    images = {} if shape is None else {k: torch.randint(0, 256, (n, *shape), generator=g, dtype=torch.uint8)
                                       for k in ("pixels", "next_pixels")}
    buffer.add_batch(torch.rand(n, obs_dim, generator=g) * 2 - 1, torch.rand(n, ACTION_DIM, generator=g) * 2 - 1,
                     -torch.ones(n), torch.rand(n, obs_dim, generator=g) * 2 - 1,
                     (torch.rand(n, generator=g) < 0.05).float(), **images)
    return buffer


def timed(fn, n: int) -> float:
    """ms per call over ``n`` calls."""
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return 1e3 * (time.perf_counter() - start) / n


def main() -> None:
    args = _runtime_env.parse_cli(BenchArgs, __file__, description=__doc__)
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    light = dict(utd_ratio=args.utd_ratio, batch_size=args.batch_size, actor_warmup_updates=0)
    state_buffer = random_buffer(g, None)
    learners = {"state utd4 b256": (SACAgent(SACConfig(obs_dim=STATE_DIM, actor_warmup_updates=0)), state_buffer),
                f"state utd{args.utd_ratio} b{args.batch_size}": (SACAgent(SACConfig(obs_dim=STATE_DIM, **light)),
                                                                  state_buffer)}
    preprocess = {}
    frame = torch.randint(0, 256, (1, 256, 256, 3), generator=g, dtype=torch.uint8)
    matcher = make_matcher(DEFAULT_MATCHER)
    prepared = matcher.prepare(frame[:, 112:144, 112:144])
    preprocess[f"matcher {DEFAULT_MATCHER}"] = lambda: matcher.match_batch(frame, prepared)
    encoders = [("", PixelConfig().strides)] + ([(" drq", (2, 1, 1, 1))] if args.drq_encoder else [])
    for size in args.image_sizes:
        buffer = random_buffer(g, size)
        for label, strides in encoders:
            pixels = PixelConfig(image_size=size, strides=strides)
            agent = PixelSACAgent(SACConfig(obs_dim=pixels.feature_dim + ACTION_DIM, **light), pixels)
            learners[f"pixels {size}{label} utd{args.utd_ratio} b{args.batch_size}"] = (agent, buffer)
            obs = {"pixels": buffer.pixels[:1], "state": buffer.obs[:1]}
            preprocess[f"pixels {size}{label}: downsample + act"] = (
                lambda a=agent, o=obs, s=size: (downsample(frame, s), a.act_on(o)))
    if args.equal_settings:
        size, pixels = args.image_sizes[0], PixelConfig(image_size=args.image_sizes[0])
        learners[f"pixels {size} utd4 b256"] = (
            PixelSACAgent(SACConfig(obs_dim=pixels.feature_dim + ACTION_DIM, actor_warmup_updates=0), pixels),
            random_buffer(g, size))
    for agent, buffer in learners.values():
        agent.update(buffer)  # warm-up
    update_ms = {name: [] for name in learners}
    step_ms = {name: [] for name in preprocess}
    for _ in range(args.rounds):
        for name, (agent, buffer) in learners.items():
            update_ms[name].append(timed(lambda: agent.update(buffer), args.updates))
        for name, fn in preprocess.items():
            step_ms[name].append(timed(fn, args.steps))
    params = {name: sum(p.numel() for m in (agent.actor, agent.critic, getattr(agent, "encoder", None)) if m
                        for p in m.parameters()) for name, (agent, _) in learners.items()}
    result = {"ms_per_update": {k: round(statistics.median(v), 2) for k, v in update_ms.items()},
              "parameters": params,
              "env_side_ms_per_step": {k: round(statistics.median(v), 3) for k, v in step_ms.items()},
              "threads": args.threads}
    for name, ms in result["ms_per_update"].items():
        print(f"{name:34s} {params[name]:9d} parameters {ms:8.1f} ms/update")
    for name, ms in result["env_side_ms_per_step"].items():
        print(f"{name:34s} {ms:8.2f} ms/step")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
