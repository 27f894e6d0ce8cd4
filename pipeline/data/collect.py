"""Recording expert demonstrations: whole episodes rolled out in workers, written in seed order.

An episode (``record_expert_episode``) runs the task wrapped by the matcher state wrapper, asks the
mink expert for the clean action, executes it with optional DART noise, and keeps per frame the
wrist image, s(t), the privileged truth, the clean action and what the step returned. With
``num_workers > 1`` each worker process owns one simulator, matcher and expert (ManiSkill's CPU
sim holds one scene per process); episodes come back in seed order, so a dataset depends only on
the seeds, not on the number of workers. The parent process alone writes the dataset.
"""

import multiprocessing as mp
import signal
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from pipeline.data.schema import environment_state_from_obs, wrist_image_from_obs
from pipeline.expert import MinkExpert, inject_noise
from pipeline.evaluation import make_servo_env
from pipeline.perception.servo_state import ServoStateWrapper


@dataclass(frozen=True)
class CollectConfig:
    matcher: str = "cnn_mobilenet_v2"
    noise: float = 0.0
    """DART noise std on the executed action (normalised units); the clean action is recorded."""
    num_distractors: int = 4
    control_mode: str = "pd_tool_vel"
    torch_threads: int = 1

    def data_settings(self) -> dict:
        """The settings that define what a recorded frame means (every field but the thread count):
        a resumed collection must use the dataset's (``DemoWriter(settings=...)``)."""
        return {k: v for k, v in asdict(self).items() if k != "torch_threads"}


@dataclass
class RecordedEpisode:
    seed: int
    frames: list[dict] = field(default_factory=list)
    success: bool = False
    final_px_error: float = float("nan")
    steps_to_threshold: int | None = None


def make_demo_env(config: CollectConfig) -> ServoStateWrapper:
    return make_servo_env(config.matcher, config.num_distractors, control_mode=config.control_mode)


def record_expert_episode(env: ServoStateWrapper, expert: MinkExpert, seed: int, noise: float) -> RecordedEpisode:
    """One seeded expert episode; the executed action's noise is drawn from a generator seeded by ``seed``."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    episode = RecordedEpisode(seed=seed)
    info = {}
    while True:
        clean = expert(obs)
        executed = inject_noise(clean, noise, rng)
        next_obs, reward, terminated, truncated, info = env.step(torch.as_tensor(executed))
        done, trunc = bool(terminated[0]) or bool(truncated[0]), bool(truncated[0]) and not bool(terminated[0])
        episode.frames.append(dict(
            image=wrist_image_from_obs(obs), state=obs["state"][0].cpu().numpy(),
            environment_state=environment_state_from_obs(obs), action=clean[0],
            reward=float(reward[0]), done=done, truncated=trunc, success=bool(info["success"][0]),
        ))
        if episode.steps_to_threshold is None and bool(info["within_threshold"][0]):
            episode.steps_to_threshold = len(episode.frames)
        obs = next_obs
        if done:
            break
    episode.success = bool(info["success"][0])
    episode.final_px_error = float(info["px_error"][0])
    return episode


_worker: dict = {}


def _init_worker(config: CollectConfig, in_subprocess: bool = False):
    if in_subprocess:  # Ctrl-C reaches the whole process group: the parent alone decides to stop
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(config.torch_threads)
    _worker["env"] = make_demo_env(config)
    _worker["expert"] = MinkExpert.from_env(_worker["env"])
    _worker["noise"] = config.noise


def _worker_episode(seed: int) -> RecordedEpisode:
    return record_expert_episode(_worker["env"], _worker["expert"], seed, _worker["noise"])


def expert_episodes(seeds: list[int], config: CollectConfig, num_workers: int = 1):
    """Yield ``RecordedEpisode`` for each seed, in order, computed by ``num_workers`` processes."""
    if num_workers <= 1:
        _init_worker(config)
        try:
            for seed in seeds:
                yield _worker_episode(seed)
        finally:
            _worker["env"].close()
        return
    with mp.get_context("spawn").Pool(num_workers, initializer=_init_worker, initargs=(config, True)) as pool:
        yield from pool.imap(_worker_episode, seeds)
