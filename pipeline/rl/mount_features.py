"""Mount features: the camera mount identified from a stacked (e, a) history, as extra network inputs.

On the uncalibrated variants the image motion per flange action is, to first order, a similarity of
the image plane (the mount's roll psi and focal factor k): de = m a_eff with one complex gain m
(complex numbers: e = e_x + i e_y, a = a_x + i a_y). An MLP on the raw history has to learn that
multiplicative identification from few demos and does not (docs/design.md, "Uncalibrated variant");
``MountFeatures`` computes it in closed form and appends to the state

    (10 Re m, 10 Im m, Re u / 10, Im u / 10, identified),   u = e(t) / m (clipped to |u| <= 20),

where m is the least-squares gain over the history window's steps with |a_eff| >= ``MIN_ACTION``,
a_eff = (2 a(t-1) + a(t-2)) / 3 (the arm lags: the camera's motion per step fits
3.2 mm a(t-1) + 1.6 mm a(t-2)), and u the error in action coordinates (a calibrated servo is
a = -gain u). ``identified`` is 1 once some step counted, else the other four are 0. Only (e_x, e_y)
and (a_x, a_y) are used (a 3-axis action's v_z and e_s pass through in the state as they are).
Units: e normalised (pixels / 128), a normalised action units; the scale factors bring the features
to ~unit size (m ~ 0.03 per action unit at the nominal depth).
"""

import torch
from torch import Tensor, nn

from pipeline.rl.augment import image_error_pairs

MIN_ACTION = 0.2
"""Smallest |a_eff| (normalised) whose step enters the estimate (below it de is matcher noise)."""
MAX_U = 20.0
"""Clip of |u| (normalised error per unit gain)."""
NUM_FEATURES = 5


class MountFeatures(nn.Module):
    """Appends the mount features to a history-stacked matcher state (B, obs_dim) -> (B, obs_dim + 5)."""

    def __init__(self, error_dims: tuple[int, ...], previous_action_dims: tuple[int, ...], action_dim: int):
        super().__init__()
        steps = len(error_dims) // action_dim
        if steps < 2 or len(previous_action_dims) != steps * action_dim:
            raise ValueError(f"mount features need a history (>= 2 stacked steps), got error_dims {error_dims}")
        self.register_buffer("e_index", image_error_pairs(error_dims, action_dim))  # (steps, 2): x, y per step
        self.register_buffer("a_index", image_error_pairs(previous_action_dims, action_dim))

    def forward(self, state: Tensor) -> Tensor:
        e = torch.complex(state[:, self.e_index[:, 0]], state[:, self.e_index[:, 1]])        # (B, steps), oldest first
        a_prev = torch.complex(state[:, self.a_index[:, 0]], state[:, self.a_index[:, 1]])   # a(t_j - 1) of step j
        de = e[:, 1:] - e[:, :-1]
        a_eff = (2 * a_prev[:, 1:] + a_prev[:, :-1]) / 3
        use = (a_eff.abs() >= MIN_ACTION).to(state.dtype)
        numerator = (use * a_eff.conj() * de).sum(-1)
        denominator = (use * a_eff.abs() ** 2).sum(-1)
        identified = (denominator > 0).to(state.dtype)
        m = numerator / denominator.clamp_min(1e-9)
        usable = m.abs() > 1e-6
        u = torch.where(usable, e[:, -1] / torch.where(usable, m, torch.ones_like(m)), torch.zeros_like(m))
        u = u * (MAX_U / u.abs().clamp_min(MAX_U))
        features = torch.stack([10 * m.real, 10 * m.imag, u.real / 10, u.imag / 10, identified], -1)
        return torch.cat([state, features * identified[:, None]], -1)
