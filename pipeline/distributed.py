"""Episodes and training runs on a Ray cluster (optional: ``make test-ray`` installs Ray from its lock).

Nothing here is imported unless a script is given ``--ray``; Ray itself is imported inside the
functions. The design (docs/design.md, "Ray"):

- **Episodes** (``ray_episodes``): one Ray actor per worker (``EpisodeWorker``), each creating its
  one-scene servo env once and running whole seeded episodes with ``pipeline.rollout.run_episode``
  - the same code as a local run, so an episode depends on its seed only. The driver keeps at
  most ``IN_FLIGHT_PER_WORKER`` seeds queued per worker, gathers results as they finish and
  yields them in seed order; only the driver writes anything to disk. Workers need no shared
  filesystem: an episode travels back as an object (images included).
- **A worker that dies** (``ray.exceptions.RayActorError``): the episodes finished before it, in
  seed order, are still yielded; then ``WorkerDied`` is raised naming the first missing seed, and
  the caller's ``--resume`` fills in the rest.
- **Training runs** (``ray_sweep``): one Ray task per run (``num_cpus=1``), which trains in a
  scratch directory on its node and returns the result and the run's files as bytes; the driver
  writes them under ``<out>/<run name>/``; the demo dataset travels to the tasks as an object.
"""

import dataclasses
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import torch

from pipeline.rollout import Episode, run_episode

IN_FLIGHT_PER_WORKER = 2
"""Seeds queued per worker: one running, one ready, so a worker never waits for the driver."""


class WorkerDied(RuntimeError):
    """A Ray worker died; the episodes before ``first_missing_seed`` were delivered."""

    def __init__(self, first_missing_seed: int, cause: BaseException):
        super().__init__(f"a Ray worker died while running seed {first_missing_seed} ({type(cause).__name__}: "
                         f"{cause}); the episodes before it were kept")
        self.first_missing_seed = first_missing_seed


def with_ray_default(argv: list[str]) -> list[str]:
    """Command-line words with ``--ray`` given without a value turned into ``--ray local``."""
    argv = list(argv)
    for i, word in enumerate(argv):
        if word == "--ray" and (i + 1 == len(argv) or argv[i + 1].startswith("--")):
            argv.insert(i + 1, "local")
    return argv


def connect(address: str, num_cpus: int | None = None) -> None:
    """Start or join Ray: ``"local"`` starts a local instance (``num_cpus`` CPUs), ``"auto"`` or
    ``HOST:PORT`` joins a running cluster (``ray start --head``)."""
    import ray

    if ray.is_initialized():
        return
    runtime_env = {"env_vars": {"OMP_WAIT_POLICY": "PASSIVE", "HF_HUB_OFFLINE": "1", "SVT_LOG": "1"}}
    if address == "local":
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False, runtime_env=runtime_env)
    else:
        ray.init(address=address, log_to_driver=False, runtime_env=runtime_env)


class EpisodeWorker:
    """Ray actor body: one servo env built once, and a policy factory run per episode.

    ``make_env`` and ``make_policy(env)`` are picklable callables (module-level functions or
    ``functools.partial``), so the worker builds exactly what a local run builds."""

    def __init__(self, make_env, make_policy, on_step_factory=None):
        torch.set_num_threads(1)
        self.env = make_env()
        self.policy = make_policy(self.env)
        self.on_step = on_step_factory(self.policy) if on_step_factory else None

    def run(self, seed: int, record: bool = False) -> Episode:
        return run_episode(self.env, self.policy, seed, on_step=self.on_step, record=record)

    def ready(self) -> bool:
        return True


def ray_episodes(seeds: list[int], make_env, make_policy, on_step_factory=None, num_workers: int = 2,
                 record_seeds: frozenset[int] = frozenset(), name_prefix: str = "servo-worker") -> Iterator[Episode]:
    """Yield one ``Episode`` per seed, in seed order, computed by ``num_workers`` Ray actors (named
    ``<name_prefix>-<i>``). Call ``connect`` first."""
    import ray

    actor_class = ray.remote(num_cpus=1)(EpisodeWorker)
    workers = [actor_class.options(name=f"{name_prefix}-{i}").remote(make_env, make_policy, on_step_factory)
               for i in range(min(num_workers, len(seeds)))]
    try:
        ray.get([w.ready.remote() for w in workers])
        queue = list(seeds)[::-1]
        in_flight: dict = {}  # object ref -> (seed, worker)
        finished: dict[int, Episode] = {}
        order, next_to_yield = list(seeds), 0

        def submit(worker):
            seed = queue.pop()
            in_flight[worker.run.remote(seed, seed in record_seeds)] = (seed, worker)

        for worker in workers:
            for _ in range(IN_FLIGHT_PER_WORKER):
                if queue:
                    submit(worker)
        while in_flight:
            done, _ = ray.wait(list(in_flight), num_returns=1)
            seed, worker = in_flight.pop(done[0])
            try:
                finished[seed] = ray.get(done[0])
            except ray.exceptions.RayActorError as error:
                while next_to_yield < len(order) and order[next_to_yield] in finished:
                    yield finished.pop(order[next_to_yield])
                    next_to_yield += 1
                raise WorkerDied(order[next_to_yield], error) from error
            if queue:
                submit(worker)
            while next_to_yield < len(order) and order[next_to_yield] in finished:
                yield finished.pop(order[next_to_yield])
                next_to_yield += 1
    finally:
        for worker in workers:
            ray.kill(worker)


def pack_dataset(root: Path) -> dict[str, bytes]:
    """A LeRobot dataset's ``meta/``, ``data/`` and ``videos/`` as ``{relative path: bytes}``
    (training reads only the tables, but lerobot checks that every episode's video is present and
    otherwise tries the hub)."""
    return {str(p.relative_to(root)): p.read_bytes()
            for folder in ("meta", "data", "videos") for p in sorted((root / folder).rglob("*")) if p.is_file()}


def _unpack(files: dict[str, bytes], root: Path) -> None:
    for name, data in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)


def _train_remote(train: Callable, config, demo_files: dict[str, bytes] | None) -> tuple[dict, dict[str, bytes]]:
    """``train(config)`` in a scratch directory on the worker's node (the demo dataset unpacked there
    too); return its result and its files."""
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="sweep_") as scratch:
        out = Path(scratch) / "run"
        changes = {"out": out}
        if demo_files is not None:
            changes["demos"] = Path(scratch) / config.demos.name
            _unpack(demo_files, changes["demos"])
        result = train(dataclasses.replace(config, **changes))
        files = {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    return result, files


def ray_sweep(configs: list, train: Callable) -> Iterator[tuple[object, dict]]:
    """Train every ``TrainConfig`` as one Ray task running ``train`` (``pipeline.rl.train.train``);
    yield (config, result) as runs finish, after
    writing each run's files under its ``config.out`` on the driver. Demo datasets travel as
    objects (``pack_dataset``), so workers need no shared filesystem. Call ``connect`` first."""
    import ray

    task = ray.remote(num_cpus=1)(_train_remote)
    tables = {config.demos: ray.put(pack_dataset(config.demos))
              for config in configs if config.bc_warmstart and config.demos is not None}
    pending = {task.remote(train, config, tables.get(config.demos) if config.bc_warmstart else None): config
               for config in configs}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        config = pending.pop(done[0])
        result, files = ray.get(done[0])
        _unpack(files, config.out)
        yield config, {**result, "out": str(config.out)}
