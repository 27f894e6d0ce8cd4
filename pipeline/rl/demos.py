"""Demo transitions from a LeRobot v3 dataset (schema: ``pipeline/data/schema.py``), as a replay buffer.

Only the low-dimensional parquet columns are read (``LeRobotDataset.hf_dataset``); no video frame
is decoded. Frame t holds s(t), a(t) and the outcome of a(t) (``next.reward``, ``next.done``,
``next.truncated``). Within an episode s' is the next frame's state and ``terminated`` is 0. The
last frame of an episode:
- ``next.done`` and not ``next.truncated`` (success or failure): kept, ``terminated = 1``
  (s' is unused by the TD target; it is set to s);
- a time-limit truncation (or an episode cut off with neither flag): dropped, because the state
  after the last action is not recorded and bootstrapping from a stand-in would be biased.
A dataset without a ``next.truncated`` column is read as never truncated.

Which action: with DART noise the dataset's ``action`` is the clean expert label, while the step
was taken with the noisy one. ``actions="executed"`` (the default, for TD learning) takes a(t) from
s(t+1)'s last ``action_dim`` entries, a(t-1) of the next frame, i.e. the action really applied
(the recorded one on an episode's last frame). ``actions="recorded"`` keeps the clean labels, for
behaviour cloning. Without noise the two are the same.
"""

import json
from pathlib import Path
from typing import Literal

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from pipeline.data.schema import legacy_schema_problem
from pipeline.data.validate import INFO_PATH, RUNS_LOG, require_intact
from pipeline.servo_state import step_state_size
from pipeline.rl.buffer import ReplayBuffer

AT_LEAST = ("history",)
"""Settings whose recorded value may exceed the agent's (``demo_buffer(history=k)`` keeps the last k + 1 steps)."""



class DemoSettingsError(ValueError):
    """The demos were recorded with other data settings than the agent's (``check_demo_settings``)."""


COLUMNS = ("observation.state", "action", "next.reward", "next.done", "episode_index", "frame_index")
Actions = Literal["executed", "recorded"]


def transitions_from_frames(state: np.ndarray, action: np.ndarray, reward: np.ndarray, done: np.ndarray,
                            truncated: np.ndarray, episode_index: np.ndarray, frame_index: np.ndarray,
                            actions: Actions = "executed") -> dict[str, np.ndarray]:
    """Per-frame columns (any row order) -> transition arrays (obs, action, reward, next_obs, terminated)."""
    if actions not in ("executed", "recorded"):
        raise ValueError(f"actions must be 'executed' or 'recorded', got {actions!r}")
    order = np.lexsort((frame_index, episode_index))
    state, action, reward, done, truncated, episode = (np.asarray(x)[order] for x in
                                                       (state, action, reward, done, truncated, episode_index))
    last = np.append(episode[1:] != episode[:-1], True)  # last frame of its episode
    next_state = np.concatenate([state[1:], state[-1:]])
    if actions == "executed":
        action = np.where(last[:, None], action, next_state[:, -action.shape[1]:])
    terminated = last & done & ~truncated
    keep = ~last | terminated
    next_state[terminated] = state[terminated]
    return {"obs": state[keep], "action": action[keep], "reward": reward[keep], "next_obs": next_state[keep],
            "terminated": terminated[keep].astype(np.float32)}


def recorded_settings(root: str | Path) -> dict | None:
    """The data settings the dataset at ``root`` was last recorded with (its ``collect_runs.json``), or None."""
    path = Path(root) / RUNS_LOG
    runs = json.loads(path.read_text()) if path.is_file() else []
    return next((run["settings"] for run in reversed(runs) if "settings" in run), None)


def check_schema(root: str | Path) -> None:
    """Refuse a dataset of schema 1 (``schema.legacy_schema_problem``: ``DemoSettingsError`` with the
    command that records it again); its ``meta/info.json`` alone is read."""
    features = json.loads((Path(root) / INFO_PATH).read_text()).get("features", {})
    if legacy := legacy_schema_problem(root, features, (recorded_settings(root) or {}).get("variant", "default")):
        raise DemoSettingsError(legacy)


def check_demo_settings(root: str | Path, **expected) -> None:
    """Refuse demos recorded with other data settings than ``expected`` (e.g. ``variant``, ``history``,
    ``matcher``: a ``MatcherConfig.to_record()``), as the dataset's run log (``collect_runs.json``)
    states them, naming every differing field; refuse a dataset recorded before matchers were
    recorded as configurations, with the command that records it again. A longer recorded
    ``history`` is fine: ``demo_buffer(history=k)`` keeps the last k + 1 steps of it. A dataset of
    schema 1 is refused (``check_schema``)."""
    if (Path(root) / INFO_PATH).is_file():
        check_schema(root)
    recorded = recorded_settings(root)
    if recorded is None:
        return
    variant = recorded.get("variant", "default")
    if not isinstance(recorded.get("matcher"), dict):
        raise DemoSettingsError(
            f"the demos at {root} were recorded before matchers were recorded as configurations (matcher "
            f"{recorded.get('matcher')!r}); record them again: python scripts/collect_demos.py --variant {variant} "
            f"--root {root} --overwrite")
    wrong = {k: (recorded.get(k), v) for k, v in expected.items()
             if (recorded.get(k, -1) < v if k in AT_LEAST else recorded.get(k) != v)}
    if wrong:
        differing = [f"{k} {old!r} (demos) vs {new!r} (agent)" for k, (old, new) in wrong.items() if k != "matcher"]
        if "matcher" in wrong:
            old, new = wrong["matcher"]
            differing += [f"matcher.{k} {old.get(k)!r} (demos) vs {new.get(k)!r} (agent)"
                          for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
        raise DemoSettingsError(f"the demos at {root} were recorded with other settings than this agent's: "
                                + "; ".join(differing) + ". Record demos with this agent's --variant, --matcher, "
                                "--relocalise and at least its --history (collect_demos.py), or train with theirs")


def demo_buffer(root: str | Path, repo_id: str | None = None, capacity: int | None = None,
                actions: Actions = "executed", history: int | None = None, check: bool = True) -> ReplayBuffer:
    """A demo ``ReplayBuffer`` (``is_demo=True``) with every usable transition of the dataset at ``root``.

    ``history``: keep only the last history + 1 per-step states of a state recorded with a longer
    history (the same episodes as a recording with that history; None: the state as recorded).
    ``check``: first check the dataset as ``--resume`` does (``validate.require_intact``:
    ``DatasetNotIntactError`` naming the repair command); False where the caller just did. A dataset
    of schema 1 is refused (``DemoSettingsError``) with the command that records it again."""
    root = Path(root)
    if check:
        require_intact(root)
    check_schema(root)
    dataset = LeRobotDataset(repo_id or f"local/{root.name}", root=root)
    table = dataset.hf_dataset
    columns = [c for c in (*COLUMNS, "next.truncated") if c in table.column_names]
    frames = table.select_columns(columns).with_format("numpy")[:]
    truncated = frames.get("next.truncated", np.zeros_like(frames["next.done"]))
    state = frames["observation.state"]
    if history is not None:
        keep = (history + 1) * step_state_size(frames["action"].shape[1])
        if keep > state.shape[1]:
            raise ValueError(f"{root} holds states of {state.shape[1]} entries, fewer than the {keep} of history "
                             f"{history}; record the demos with --history {history} or more")
        state = state[:, -keep:]
    transitions = transitions_from_frames(
        state, frames["action"], frames["next.reward"], frames["next.done"].astype(bool),
        truncated.astype(bool), frames["episode_index"], frames["frame_index"], actions)
    return ReplayBuffer.from_arrays(**transitions, capacity=capacity, is_demo=True)
