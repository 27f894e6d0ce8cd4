"""Where a trained agent's final pixel error comes from: its policy and critic near the goal.

    .venv/bin/python scripts/bench/near_goal_diagnostics.py --demos datasets/default_demos \
        --checkpoint bc=runs/default_warm_seed0/agent_bc.pt sac=runs/default_warm_seed0/agent.pt

Reads the demo states (the mink expert's episodes, DART noise) and, per checkpoint, on the demo
states inside the success threshold (||e|| < E_THRESH, "in") and outside it ("out"):

- ``rest_px``: the median over "in" states of ||e0||, the error at which the deterministic action
  is zero with the camera at rest (a(t-1) = 0, the state's score; ``pipeline.rl.rest_point``); a
  policy that commands motion at the goal stops short of it by this much (px);
- ``gain_in``: the servo's gain at its rest point (mean diagonal of d tanh(mu) / d e, action units
  per normalised error; IBVS in ``evaluate.py`` uses 10), and ``contraction_in`` the share of the
  error left after one step there, 1 - gain x ``px_per_action`` / 128 (IBVS: 0.73);
- ``action_gap_in``: mean |tanh(mu(s)) - expert label| per axis on "in" states (action units);
- ``std_in``: the mean std of the pre-tanh Gaussian on "in" states, and ``jitter_px_in`` the
  per-step image motion it causes (``std_in`` x ``px_per_action``, measured from the demos as the
  least-squares slope of the error change over the executed action, px per unit action per step);
- ``alpha``: the temperature;
- ``q_slope_in``: least-squares slope of Q(s, pi(s)) over ||e|| (in px) on "in" states: 0 means
  the critic does not care how close the servo is once inside the threshold;
- ``grad_cos_in`` / ``grad_cos_out``: median cosine between dQ/da at a = pi(s) and the action
  that reduces the error (+e, as for the IBVS law a = k e); ~0 is noise, 1 is a useful signal;
- ``grad_over_q_in``: median |dQ/da| / mean|Q| on "in" states, the size of the Q term's
  action-gradient in the TD3+BC actor loss (compare 2 x bc_weight x action_gap_in).

Prints one JSON line per checkpoint, then all of them together.
"""

import json
from dataclasses import dataclass
from pathlib import Path

import _paths  # noqa: F401,E402  (scripts/ on sys.path)
import _runtime_env  # noqa: E402  (before torch)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from pipeline.servo_state import HALF_IMAGE_PX  # noqa: E402
from pipeline.rl.demos import demo_buffer  # noqa: E402
from pipeline.rl.rest_point import gain_at_rest, rest_error  # noqa: E402
from pipeline.rl.sac import SACAgent  # noqa: E402


@dataclass
class DiagnosticsArgs:
    demos: Path
    """LeRobot dataset from collect_demos.py (its states are the ones probed)."""
    checkpoint: tuple[str, ...]
    """Agents from train_sac.py as [LABEL=]PATH (agent_bc.pt, agent.pt)."""


def px_per_action(demos) -> float:
    """Image motion per unit executed action per step (px), from consecutive demo states."""
    alive = demos.terminated[:len(demos)] == 0
    d_error = (demos.next_obs[:len(demos), :2] - demos.obs[:len(demos), :2])[alive] * HALF_IMAGE_PX
    action = demos.action[:len(demos)][alive]
    return float(-(d_error * action).sum() / (action * action).sum())


def diagnose(agent: SACAgent, obs: torch.Tensor, expert_action: torch.Tensor, gain_px: float) -> dict:
    e_thresh = agent.cfg.e_thresh
    error = torch.linalg.norm(obs[:, :2], dim=-1)
    inside = error < e_thresh
    with torch.no_grad():
        mean, log_std = agent.actor(obs)
    action = torch.tanh(mean).requires_grad_(True)
    q = agent.critic(obs, action).min(0).values
    (grad,) = torch.autograd.grad(q.sum(), action)
    q = q.detach()
    cos = torch.nn.functional.cosine_similarity(grad, obs[:, :2], dim=-1)
    q_in, e_in_px = q[inside].numpy(), error[inside].numpy() * HALF_IMAGE_PX
    std_in = float(log_std[inside].exp().mean())
    rest = rest_error(agent, obs[inside])
    gain = float(torch.diagonal(gain_at_rest(agent, obs[inside], rest), dim1=-2, dim2=-1).mean())
    return dict(
        rest_px=round(float(torch.linalg.norm(rest, dim=-1).median()) * HALF_IMAGE_PX, 3),
        gain_in=round(gain, 2), contraction_in=round(1 - gain * gain_px / HALF_IMAGE_PX, 3),
        action_gap_in=round(float((action.detach() - expert_action)[inside].abs().mean()), 4),
        std_in=round(std_in, 4), jitter_px_in=round(std_in * gain_px, 3), alpha=round(agent.alpha, 4),
        q_slope_in=round(float(np.polyfit(e_in_px, q_in, 1)[0]), 4),
        grad_cos_in=round(float(cos[inside].median()), 3), grad_cos_out=round(float(cos[~inside].median()), 3),
        grad_over_q_in=round(float(grad[inside].norm(dim=-1).median() / q.abs().mean()), 4),
        states_in=int(inside.sum()), states_out=int((~inside).sum()))


def main(argv=None) -> dict:
    args = _runtime_env.parse_cli(DiagnosticsArgs, __file__, args=argv, description=__doc__)
    missing = [item for item in args.checkpoint if not Path(item.rpartition("=")[2]).is_file()]
    if missing:
        raise SystemExit(f"near_goal_diagnostics: --checkpoint {' '.join(missing)}: not a file "
                         "(train one with scripts/train_sac.py)")
    torch.set_num_threads(1)
    executed, recorded = demo_buffer(args.demos), demo_buffer(args.demos, actions="recorded")
    gain_px = px_per_action(executed)
    obs, expert_action = recorded.obs[:len(recorded)], recorded.action[:len(recorded)]
    results = {}
    for item in args.checkpoint:
        label, _, path = item.rpartition("=")
        results[label or path] = diagnose(SACAgent.load(path), obs, expert_action, gain_px)
        print(json.dumps({"checkpoint": label or path, "px_per_action": round(gain_px, 3), **results[label or path]}))
    print(json.dumps(results))
    return results


if __name__ == "__main__":
    main()
