"""End-to-end pixel SAC (DrQ / DrQ-v2 style): a small conv encoder trained through the critic.

The agent sees what the matcher sees, without the matcher: ``obs["pixels"]``, the current wrist
image and the episode's goal image stacked as 6 uint8 channels at ``image_size`` x ``image_size``
(``pipeline.pixel_state``), plus ``obs["state"]`` = a(t-1). The goal image is the picture the 32 px
template is cut from (its centre), under nominal light.

- ``PixelEncoder``: pixels / 255 - 0.5 -> 3x3 convolutions (ReLU) -> flatten -> Linear ->
  LayerNorm -> tanh, a ``feature_dim`` vector (Yarats et al. 2021's SAC-AE/DrQ encoder, fewer
  and strided layers so that an update fits this 2-core CPU; docs/design.md "Perception ablation").
- ``random_shift``: DrQ's augmentation - replicate-pad by ``shift_pad`` and crop back at a random
  integer offset, one offset per sample for all 6 channels, so the wrist-to-goal displacement (what
  servoing needs) is kept while the absolute position is jittered.
- ``PixelSACAgent``: ``SACAgent``'s losses and ``update`` unchanged, on the input
  (encoder(shift(pixels)), a(t-1)). Every critic batch is encoded with gradient (the critic
  optimiser also steps the encoder); s' is encoded without gradient by the same encoder and fed to
  the target critics (DrQ-v2: no target encoder; K = M = 1 augmentations); the actor gets the
  features detached, so the actor loss never reaches the encoder (DrQ). Acting encodes the
  unshifted pixels.

No warm start: the demo datasets hold the wrist images as video, which ``demo_buffer`` does not
decode, so the pretraining methods refuse. CPU only, like ``SACAgent``.
"""

from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from pipeline.rl.buffer import Batch
from pipeline.rl.sac import SACAgent, SACConfig, Sampler, adam

PIXEL_CHANNELS = 6
"""Wrist RGB + goal RGB."""


@dataclass
class PixelConfig:
    image_size: int = 64
    """Side (px) of the downsampled wrist and goal images (from 256; 64 measured against 84 in
    docs/design.md)."""
    channels: int = 32
    """Filters of every convolution."""
    strides: tuple[int, ...] = (2, 2, 1)
    """Stride of each 3x3 convolution (DrQ at 84 px: 2, 1, 1, 1)."""
    feature_dim: int = 50
    """Encoder output size (DrQ: 50)."""
    shift_pad: int = 4
    """Random shift of up to +-shift_pad px (DrQ: 4 at 84 px)."""


class PixelEncoder(nn.Module):
    """(B, 6, S, S) uint8 or float in [0, 255] -> (B, feature_dim) in [-1, 1]."""

    def __init__(self, cfg: PixelConfig):
        super().__init__()
        layers, in_channels = [], PIXEL_CHANNELS
        for stride in cfg.strides:
            layers += [nn.Conv2d(in_channels, cfg.channels, 3, stride=stride), nn.ReLU()]
            in_channels = cfg.channels
        self.convs = nn.Sequential(*layers, nn.Flatten())
        with torch.no_grad():
            flat = self.convs(torch.zeros(1, PIXEL_CHANNELS, cfg.image_size, cfg.image_size)).shape[1]
        self.head = nn.Sequential(nn.Linear(flat, cfg.feature_dim), nn.LayerNorm(cfg.feature_dim), nn.Tanh())

    def forward(self, pixels: Tensor) -> Tensor:
        return self.head(self.convs(pixels.float() / 255.0 - 0.5))


def random_shift(pixels: Tensor, pad: int, generator: torch.Generator) -> Tensor:
    """Each image of (B, C, H, W) replicate-padded by ``pad`` and cropped back to H x W at a random
    integer offset in [0, 2 pad]^2 (one offset per image, shared by its channels); float out.

    Pads the uint8 images by edge copies and crops by slicing (3x faster here than a float pad and
    one gather: 14 against 44 ms for 128 images of 6 x 64 x 64)."""
    b, _, h, w = pixels.shape
    rows = torch.cat([pixels[:, :, :1].expand(-1, -1, pad, -1), pixels, pixels[:, :, -1:].expand(-1, -1, pad, -1)], 2)
    padded = torch.cat([rows[..., :1].expand(-1, -1, -1, pad), rows, rows[..., -1:].expand(-1, -1, -1, pad)], 3)
    offsets = torch.randint(0, 2 * pad + 1, (b, 2), generator=generator).tolist()
    return torch.stack([padded[i, :, dy:dy + h, dx:dx + w] for i, (dy, dx) in enumerate(offsets)]).float()


class _EncodedSampler:
    """A sampler whose batches carry encoder features in place of obs / next_obs (see the module)."""

    def __init__(self, sampler: Sampler, agent: "PixelSACAgent"):
        self.sampler, self.agent = sampler, agent

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        batch = self.sampler.sample(batch_size, generator)
        if batch.pixels is None:
            raise ValueError("the pixel agent samples images: give it a ReplayBuffer made with image_shape=...")
        obs = self.agent.features(batch.pixels, batch.obs, augment=True)
        with torch.no_grad():
            next_obs = self.agent.features(batch.next_pixels, batch.next_obs, augment=True)
        return batch._replace(obs=obs, next_obs=next_obs)


class PixelSACAgent(SACAgent):
    """SAC on (encoder(pixels), a(t-1)). ``cfg.obs_dim`` is the actor/critic input size:
    ``pixels.feature_dim`` + the low-dimensional state size (``obs["state"]``)."""

    def __init__(self, cfg: SACConfig, pixels: PixelConfig):
        if cfg.goal_rest_weight > 0:
            raise ValueError("the goal-rest term sets the state's error entries to 0, and the pixel agent's state has "
                             "none; use goal_rest_weight 0")
        if cfg.mount_features or cfg.mount_rotation_augment:
            raise ValueError("mount_features and the rotation augmentation read the matcher errors of the state, "
                             "which the pixel agent's input does not hold; leave them off with --agent pixels")
        if cfg.obs_dim <= pixels.feature_dim:
            raise ValueError(f"obs_dim ({cfg.obs_dim}) must be feature_dim ({pixels.feature_dim}) + the state size")
        super().__init__(cfg)
        self.pixels = pixels
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            self.encoder = PixelEncoder(pixels)
        self.critic_opt = adam([*self.critic.parameters(), *self.encoder.parameters()], cfg.lr)

    def features(self, pixels: Tensor, state: Tensor, augment: bool) -> Tensor:
        """(B, obs_dim) actor/critic input: encoder features (shifted pixels with ``augment``), then the state."""
        pixels = random_shift(pixels, self.pixels.shift_pad, self.generator) if augment else pixels
        return torch.cat([self.encoder(pixels), state.float()], -1)

    @torch.no_grad()
    def act_on(self, obs: dict, deterministic: bool = False) -> Tensor:
        return self.act(self.features(obs["pixels"].cpu(), obs["state"].cpu(), augment=False), deterministic)

    def update(self, sampler: Sampler) -> dict[str, float]:
        return super().update(_EncodedSampler(sampler, self))

    def actor_loss(self, batch: Batch, *args, **kwargs):
        """``SACAgent.actor_loss`` on detached features: the encoder learns through the critic only."""
        return super().actor_loss(batch._replace(obs=batch.obs.detach()), *args, **kwargs)

    def pretrain_actor(self, demos: Sampler) -> float:
        raise NotImplementedError("the pixel agent has no warm start (the demos' images are video, not in the buffer)")

    pretrain_critic = pretrain_actor

    def state_dict(self) -> dict:
        return super().state_dict() | {"pixels": asdict(self.pixels), "encoder": self.encoder.state_dict()}

    @classmethod
    def from_state_dict(cls, state: dict) -> "PixelSACAgent":
        agent = super().from_state_dict(state, pixels=PixelConfig(**{**state["pixels"],
                                                                     "strides": tuple(state["pixels"]["strides"])}))
        agent.encoder.load_state_dict(state["encoder"])
        return agent
