"""Rotation augmentation of matcher-state transitions: mount rotation (uncalibrated variants).

Turning the camera about its optical axis by an angle theta turns every matcher error
e = (e_x, e_y) (normalised image coordinates about the image centre, x right, y down) by theta and
changes nothing else a transition holds: the action is a flange-frame velocity, the score gamma and
the reward (a function of ||e||) are invariant. So a transition recorded under mount psi, with the
errors of every stacked step of s and s' turned by one theta (counter-clockwise in the x-right,
y-down image: (x, y) -> (x cos - y sin, x sin + y cos)), is a transition under mount psi - theta.
Sampling theta ~ U(-pi, pi) per transition makes each demo and online transition stand for every
psi: a policy can no longer fit the mounts of its few episodes and has to read the mount from the
(e, a) history. Exact up to the mount's tilt (<= 3 deg) and the matcher's goal offset s*.
"""

import math

import torch
from torch import Tensor

from pipeline.rl.buffer import Batch


def image_error_pairs(error_dims: tuple[int, ...], action_dim: int) -> Tensor:
    """(steps, 2) state indices of the x and y entries of every stacked step: (e_x, e_y) from
    ``error_dims`` = (e_x, e_y[, e_s]) per step, or (a_x, a_y) from ``previous_action_dims``; both
    hold ``action_dim`` entries per step (``servo_state.state_layout``)."""
    if len(error_dims) % action_dim:
        raise ValueError(f"error_dims {error_dims} must hold {action_dim} entries per stacked step")
    return torch.tensor([error_dims[i:i + 2] for i in range(0, len(error_dims), action_dim)])


def rotate_image_errors(batch: Batch, pairs: Tensor, generator: torch.Generator) -> Batch:
    """``batch`` with the (x, y) ``pairs`` of obs and next_obs turned by one angle per transition,
    uniform in [-pi, pi) (``pairs`` from ``image_error_pairs``)."""
    theta = (2 * torch.rand(batch.obs.shape[0], generator=generator) - 1) * math.pi
    cos, sin = torch.cos(theta)[:, None], torch.sin(theta)[:, None]

    def turned(values: Tensor, pairs: Tensor) -> Tensor:
        x, y = values[:, pairs[:, 0]], values[:, pairs[:, 1]]
        out = values.clone()
        out[:, pairs[:, 0]], out[:, pairs[:, 1]] = cos * x - sin * y, sin * x + cos * y
        return out
    return batch._replace(obs=turned(batch.obs, pairs), next_obs=turned(batch.next_obs, pairs))
