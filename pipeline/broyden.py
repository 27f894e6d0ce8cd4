"""Uncalibrated IBVS: the image Jacobian estimated online with Broyden rank-1 updates.

Jagersand, Fuentes & Nelson 1997 ("Experimental evaluation of uncalibrated visual servoing for
precision manipulation"); Hosoda & Asada 1994 ("Versatile visual servoing without knowledge of true
Jacobian"). The controller knows neither the camera mount nor the focal length; it sees only the
matcher's features f(t) (the state's e_x, e_y and, with a 3-axis action, e_s) and the actions it
applied. Per control step it models

    f(t+1) - f(t) = J a(t)          J: (features x action axes), normalised error per unit action per step

and, per env:

1. **Probing** (``probe_steps`` steps per action axis): the action ``probe`` along one axis at a
   time; J's column j is the mean feature change per unit action over axis j's probe steps.
2. **Control**: a = -gain J^+ f (``J^+`` damped least squares), scaled down uniformly into [-1, 1]
   (the direction is kept); ``gain`` is the fraction of the error the model removes per step.
3. **Broyden update** after every control step whose action is at least ``min_update_action`` long:
   J += alpha (df - J da) da^T / (da^T da), with da = a(t-1) as the state reports it (the action the
   task applied, clipped) and df the change of the features.

``BroydenIBVS`` is a stateful batched policy for ``pipeline.rollout.run_episodes`` (``reset(env_indices,
seeds)`` starts the probing again for those envs); ``BroydenJacobian`` is the estimator alone.
"""

from dataclasses import dataclass

import numpy as np
import torch

from pipeline.servo_state import current_step_state, state_layout


class BroydenJacobian:
    """Batched Broyden estimate of linear maps J (num_envs, n_out, n_in) with df = J da."""

    def __init__(self, num_envs: int, n_out: int, n_in: int, alpha: float = 1.0):
        if not 0 < alpha <= 1:
            raise ValueError(f"alpha must be in (0, 1], got {alpha}")
        self.alpha = alpha
        self.jacobian = np.zeros((num_envs, n_out, n_in))

    def update(self, rows: np.ndarray, df: np.ndarray, da: np.ndarray) -> None:
        """Rank-1 secant update of the envs ``rows`` from their feature changes df (len(rows), n_out)
        and actions da (len(rows), n_in); a row with da = 0 is left as it is."""
        j = self.jacobian[rows]
        norm2 = np.einsum("ni,ni->n", da, da)
        residual = df - np.einsum("noi,ni->no", j, da)
        step = self.alpha * residual[:, :, None] * da[:, None, :] / np.maximum(norm2, 1e-12)[:, None, None]
        self.jacobian[rows] = j + np.where(norm2[:, None, None] > 0, step, 0.0)

    def solve(self, rows: np.ndarray, target: np.ndarray, damping: float = 1e-6) -> np.ndarray:
        """Damped least-squares x with J x = target for the envs ``rows`` (len(rows), n_in)."""
        j = self.jacobian[rows]
        jt = np.transpose(j, (0, 2, 1))
        normal = jt @ j + damping * np.eye(j.shape[2])
        return np.linalg.solve(normal, np.einsum("nio,no->ni", jt, target)[..., None])[..., 0]


@dataclass
class BroydenConfig:
    """Settings of ``BroydenIBVS`` (see the module docstring)."""

    gain: float = 0.3
    """Fraction of the feature error the model removes per control step."""
    probe: float = 0.5
    """Probe action along each axis (normalised action units)."""
    probe_steps: int = 2
    """Probe steps per action axis."""
    alpha: float = 1.0
    """Broyden update rate in (0, 1]."""
    min_update_action: float = 0.2
    """Smallest |a(t-1)| (normalised) that updates J: near the goal the actions are tiny and the
    feature change is mostly matcher noise."""
    damping: float = 1e-6
    """Damping of the least-squares inverse of J (per squared normalised-error unit)."""


class BroydenIBVS:
    """Uncalibrated IBVS on the matcher state (batched over ``num_envs``; see the module docstring).

    >>> policy = BroydenIBVS(num_envs=1, action_dim=2)
    >>> action = policy(obs)             # obs["state"] from ServoStateWrapper
    """

    def __init__(self, num_envs: int, action_dim: int, config: BroydenConfig | None = None):
        self.config = c = config or BroydenConfig()
        if c.probe_steps < 1 or not 0 < c.probe <= 1:
            raise ValueError(f"probe_steps must be >= 1 and probe in (0, 1], got {c.probe_steps}, {c.probe}")
        self.num_envs, self.action_dim = num_envs, action_dim
        self.features = list(state_layout(action_dim)[0])
        self.estimator = BroydenJacobian(num_envs, len(self.features), action_dim, c.alpha)
        self.steps = np.zeros(num_envs, dtype=int)
        """Actions taken since each env's reset."""
        self.previous = np.zeros((num_envs, len(self.features)))
        self.probe_sum = np.zeros((num_envs, len(self.features), action_dim))

    @property
    def probe_length(self) -> int:
        return self.action_dim * self.config.probe_steps

    def reset(self, env_indices, seeds=None) -> None:
        rows = np.asarray(env_indices, dtype=int)
        self.steps[rows] = 0
        self.probe_sum[rows] = 0
        self.estimator.jacobian[rows] = 0

    def _learn(self, f: np.ndarray, applied: np.ndarray) -> None:
        """Use the feature change since the previous call (caused by the action ``applied``)."""
        c = self.config
        df = f - self.previous
        probing = np.flatnonzero((self.steps >= 1) & (self.steps <= self.probe_length))
        for i in probing:  # the previous action probed axis (steps - 1) // probe_steps
            self.probe_sum[i, :, (self.steps[i] - 1) // c.probe_steps] += df[i] / c.probe
        done = probing[self.steps[probing] == self.probe_length]
        self.estimator.jacobian[done] = self.probe_sum[done] / c.probe_steps
        tracking = np.flatnonzero((self.steps > self.probe_length)
                                  & (np.linalg.norm(applied, axis=-1) >= c.min_update_action))
        if len(tracking):
            self.estimator.update(tracking, df[tracking], applied[tracking])

    def __call__(self, obs: dict) -> torch.Tensor:
        state = current_step_state(torch.as_tensor(obs["state"]), self.action_dim).double().cpu().numpy()
        f, applied = state[:, self.features], state[:, -self.action_dim:]
        self._learn(f, applied)
        c = self.config
        action = np.zeros((self.num_envs, self.action_dim))
        probing = self.steps < self.probe_length
        for i in np.flatnonzero(probing):
            action[i, self.steps[i] // c.probe_steps] = c.probe
        control = np.flatnonzero(~probing)
        if len(control):
            move = -c.gain * self.estimator.solve(control, f[control], c.damping)
            action[control] = move / np.maximum(np.abs(move).max(-1, keepdims=True), 1.0)
        self.previous = f
        self.steps += 1
        return torch.as_tensor(action, dtype=torch.float32)
