"""Fixed-capacity replay buffers of transitions, and RLPD-style demo/online mixing.

A transition is (obs, action, reward, next_obs, terminated), plus (pixels, next_pixels) in a buffer
made with ``image_shape`` (uint8 images, e.g. the pixel agent's (6, 64, 64); ``pipeline.rl.drq``).
``terminated`` is 1 only when the episode really ended (success or failure): the TD target then does not bootstrap. A time-limit
truncation is stored with ``terminated = 0`` and the real final observation as ``next_obs``.
Storage is CPU torch tensors; sampling is uniform with replacement from a caller's
``torch.Generator``, so runs are reproducible.
"""

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

ArrayLike = Tensor | np.ndarray


class Batch(NamedTuple):
    obs: Tensor  # (B, obs_dim)
    action: Tensor  # (B, action_dim)
    reward: Tensor  # (B,)
    next_obs: Tensor  # (B, obs_dim)
    terminated: Tensor  # (B,) float: 1 = no bootstrap
    is_demo: Tensor  # (B,) bool: drawn from a demo buffer
    pixels: Tensor | None = None  # (B, *image_shape) uint8, buffers with images only
    next_pixels: Tensor | None = None  # (B, *image_shape) uint8


class ReplayBuffer:
    """Circular buffer of ``capacity`` transitions; the oldest are overwritten when full."""

    FIELDS = ("obs", "action", "reward", "next_obs", "terminated")
    IMAGE_FIELDS = ("pixels", "next_pixels")

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, is_demo: bool = False,
                 image_shape: tuple[int, ...] | None = None):
        self.capacity, self.is_demo = capacity, is_demo
        self.image_shape = None if image_shape is None else tuple(image_shape)
        if self.image_shape is not None:  # uninitialised: memory is committed only as it fills
            self.pixels = torch.empty(capacity, *self.image_shape, dtype=torch.uint8)
            self.next_pixels = torch.empty(capacity, *self.image_shape, dtype=torch.uint8)
        self.obs = torch.zeros(capacity, obs_dim)
        self.action = torch.zeros(capacity, action_dim)
        self.reward = torch.zeros(capacity)
        self.next_obs = torch.zeros(capacity, obs_dim)
        self.terminated = torch.zeros(capacity)
        self.size = 0
        self.cursor = 0

    @classmethod
    def from_arrays(cls, obs: ArrayLike, action: ArrayLike, reward: ArrayLike, next_obs: ArrayLike,
                    terminated: ArrayLike, capacity: int | None = None, is_demo: bool = False) -> "ReplayBuffer":
        """A buffer holding the given transitions (capacity defaults to their number)."""
        buffer = cls(capacity or len(obs), np.shape(obs)[1], np.shape(action)[1], is_demo)
        buffer.add_batch(obs, action, reward, next_obs, terminated)
        return buffer

    def rows(self, index: slice) -> "ReplayBuffer":
        """A new buffer (same demo flag) holding the state transitions ``index`` of this one, in order."""
        if self.image_shape is not None:
            raise ValueError("rows: a buffer with images is not sliced (nothing needs it)")
        return ReplayBuffer.from_arrays(*(getattr(self, name)[:self.size][index] for name in self.FIELDS),
                                        is_demo=self.is_demo)

    @property
    def fields(self) -> tuple[str, ...]:
        return self.FIELDS + (self.IMAGE_FIELDS if self.image_shape is not None else ())

    def add_batch(self, obs: ArrayLike, action: ArrayLike, reward: ArrayLike, next_obs: ArrayLike,
                  terminated: ArrayLike, pixels: ArrayLike | None = None, next_pixels: ArrayLike | None = None) -> None:
        """Append N transitions (leading dim N on every argument; N = 1 for a single step). A buffer
        with ``image_shape`` also takes ``pixels`` and ``next_pixels``, uint8."""
        values = [torch.as_tensor(v, dtype=torch.float32, device="cpu")
                  for v in (obs, action, reward, next_obs, terminated)]
        if (pixels is None) != (self.image_shape is None) or (pixels is None) != (next_pixels is None):
            raise ValueError(f"add_batch: this buffer {'stores' if self.image_shape else 'has no'} images "
                             f"(image_shape={self.image_shape}); pass pixels and next_pixels exactly when it does")
        if pixels is not None:
            images = [torch.as_tensor(v, device="cpu") for v in (pixels, next_pixels)]
            for image in images:
                if image.dtype != torch.uint8 or tuple(image.shape[1:]) != self.image_shape:
                    raise ValueError(f"add_batch: images must be uint8 of shape (N, "
                                     f"{', '.join(map(str, self.image_shape))}), got {image.dtype} {tuple(image.shape)}")
            values += images
        n = len(values[0])
        if any(len(v) != n for v in values):
            raise ValueError(f"add_batch: fields have different lengths {[len(v) for v in values]}")
        values = [v[-self.capacity:] for v in values]  # more than capacity: only the newest fit
        idx = (self.cursor + torch.arange(len(values[0]))) % self.capacity
        for name, value in zip(self.fields, values):
            getattr(self, name)[idx] = value.reshape(len(idx), *getattr(self, name).shape[1:])
        self.cursor = (self.cursor + len(idx)) % self.capacity
        self.size = min(self.size + len(idx), self.capacity)

    def __len__(self) -> int:
        return self.size

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        if self.size == 0:
            raise ValueError("sample: the buffer is empty")
        idx = torch.randint(self.size, (batch_size,), generator=generator)
        return Batch(**{name: getattr(self, name)[idx] for name in self.fields},
                     is_demo=torch.full((batch_size,), self.is_demo))

    def state_dict(self) -> dict:
        """The filled part of the buffer plus its write position (for ``--resume``)."""
        return {"capacity": self.capacity, "is_demo": self.is_demo, "cursor": self.cursor, "size": self.size,
                "image_shape": self.image_shape,
                **{name: getattr(self, name)[:self.size].clone() for name in self.fields}}

    @classmethod
    def from_state_dict(cls, state: dict) -> "ReplayBuffer":
        buffer = cls(state["capacity"], state["obs"].shape[1], state["action"].shape[1], state["is_demo"],
                     state.get("image_shape"))
        for name in buffer.fields:
            getattr(buffer, name)[:state["size"]] = state[name]
        buffer.size, buffer.cursor = state["size"], state["cursor"]
        return buffer


class MixedSampler:
    """Batches with ``round(demo_fraction * B)`` demo transitions and the rest online (RLPD: 0.5).

    While the online buffer is empty every sample comes from the demo buffer."""

    def __init__(self, demo: ReplayBuffer, online: ReplayBuffer, demo_fraction: float = 0.5):
        if not 0.0 <= demo_fraction <= 1.0:
            raise ValueError(f"demo_fraction must be in [0, 1], got {demo_fraction}")
        self.demo, self.online, self.demo_fraction = demo, online, demo_fraction

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        n_demo = batch_size if len(self.online) == 0 else round(self.demo_fraction * batch_size)
        parts = [buffer.sample(n, generator) for buffer, n in ((self.demo, n_demo), (self.online, batch_size - n_demo))
                 if n > 0]
        return Batch(*(None if field[0] is None else torch.cat(field) for field in zip(*parts)))
