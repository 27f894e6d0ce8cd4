"""Where a learned servo actor comes to rest, and trimming it so that it rests at the goal.

The paper's reward (Eq. 4) is flat below the success threshold, so nothing the agent is trained on
fixes its **rest point**: the error e0 at which the deterministic action tanh(mu(s)) is zero with
the camera at rest (a(t-1) = 0). A servo stops where its action is zero, so e0 is the final error
it converges to; online fine-tuning let it drift from 0.2-0.35 px (BC) to 0.2-1.6 px
(docs/design.md, "Fine-tuning precision"). Two remedies use the one fact the task does fix below
the threshold, "at the goal, stop":

- training: ``SACConfig.goal_rest_weight`` adds ||tanh(mu(at_goal_at_rest(s)))||^2 to the actor loss;
- deployment: ``TrimmedPolicy`` feeds the actor e + e0(s) instead of e, which moves its rest point
  to e = 0 without changing its gain (the local slope) - as a pilot trims out a steady bias.
  It needs the actor only: no camera model, no image Jacobian.

Errors are normalised (pixels / 128, image x right, y down; e_s a log scale ratio), as in s(t).
The state entries involved are ``SACConfig.error_dims`` and ``SACConfig.previous_action_dims``
(``pipeline.servo_state.state_layout``).
"""

import torch
from torch import Tensor
from torch.func import jacrev, vmap


def at_goal_at_rest(state: Tensor, error_dims: tuple[int, ...], previous_action_dims: tuple[int, ...]) -> Tensor:
    """``state`` (N, obs_dim) with the error and a(t-1) set to 0 (the camera at rest at the goal),
    the matcher score kept."""
    rest = state.clone()
    rest[:, list(error_dims) + list(previous_action_dims)] = 0
    return rest


def _action_of_error(agent, state: Tensor):
    """(f, base): f(error, rest) = tanh(mu) of one state moved to rest with its error entries set to
    ``error``; base the batch moved to the goal at rest."""
    cfg = agent.cfg
    if len(cfg.error_dims) % cfg.action_dim:
        raise ValueError(f"the rest point needs as many error components as actions (per stacked step); "
                         f"error_dims {cfg.error_dims}, action_dim {cfg.action_dim}")
    base = at_goal_at_rest(state.float(), cfg.error_dims, cfg.previous_action_dims)
    select = torch.zeros(cfg.action_dim, base.shape[-1])  # one error value into every stacked step's slot
    select[[i % cfg.action_dim for i in range(len(cfg.error_dims))], list(cfg.error_dims)] = 1.0

    def action(error: Tensor, rest: Tensor) -> Tensor:
        return torch.tanh(agent.actor(rest + error @ select)[0])
    return action, base


def rest_error(agent, state: Tensor, iterations: int = 6) -> Tensor:
    """The rest point e0 (N, action_dim), normalised: the error at which ``agent``'s deterministic
    action is zero at rest (a(t-1) = 0 and, with a stacked history, every step the same; the score
    of ``state``), by Newton's method from e = 0. Each step is clipped to ||e0|| <= e_thresh: a trim
    never moves the goal by more than the success threshold (for an actor with no rest point near
    the goal, e0 stays at that bound)."""
    action, base = _action_of_error(agent, state)
    error = torch.zeros(base.shape[0], agent.cfg.action_dim)
    with torch.no_grad():
        for _ in range(iterations):
            jacobian = vmap(jacrev(action))(error, base)
            step = torch.linalg.lstsq(jacobian, vmap(action)(error, base)[..., None]).solution[..., 0]
            error = error - step
            norm = torch.linalg.norm(error, dim=-1, keepdim=True)
            error = error * torch.clamp(agent.cfg.e_thresh / norm.clamp_min(1e-12), max=1.0)
    return error


def gain_at_rest(agent, state: Tensor, rest: Tensor | None = None) -> Tensor:
    """d tanh(mu) / d e at the rest point (N, action_dim, action_dim): the servo's gain where it
    stops, in action units per normalised error (the IBVS law a = k e has k I). ``rest``: the
    states' ``rest_error`` if already solved."""
    action, base = _action_of_error(agent, state)
    with torch.no_grad():
        return vmap(jacrev(action))(rest_error(agent, state) if rest is None else rest, base)


class TrimmedPolicy:
    """The deterministic actor of ``agent`` on obs["state"] with its rest point moved to the goal:
    a = tanh(mu(s + e0(s) on the error entries of every stacked step)), so that a = 0 at e = 0 at
    rest."""

    def __init__(self, agent):
        self.agent = agent

    def __call__(self, obs: dict) -> Tensor:
        state = torch.as_tensor(obs["state"], dtype=torch.float32).cpu()
        cfg = self.agent.cfg
        shifted = state.clone()
        steps = len(cfg.error_dims) // cfg.action_dim
        shifted[:, list(cfg.error_dims)] += rest_error(self.agent, state).repeat(1, steps)
        return torch.as_tensor(self.agent.act(shifted, deterministic=True), dtype=torch.float32)
