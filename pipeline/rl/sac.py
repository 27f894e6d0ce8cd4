"""Soft Actor-Critic (Haarnoja et al. 2018) with a behaviour-cloning warm start, on a state vector.

Networks: a tanh-squashed diagonal Gaussian actor (CleanRL's log-std range) and twin Q critics
whose hidden layers carry LayerNorm (RLPD, Ball et al. 2023), each with a Polyak-averaged
target; the twins (and their targets) are one stacked ensemble (``EnsembleMLP``: one batched
matrix product per layer for both), and checkpoints of the older layout, two separate MLPs,
load through ``from_separate_critics``. Temperature: learned, target entropy ``-action_dim``.
One Adam learning rate (fused kernel) for actor, critics and temperature (the paper: 3e-4). All
losses are the ``*_loss`` methods of ``SACAgent``;
every hyper-parameter is a field of ``SACConfig``.

Warm start (``pretrain_actor``, ``pretrain_critic``):
- Actor BC: MSE between the deterministic action tanh(mu(s)) and the demo action, plus
  (log_std - log_std*)^2 with log_std* the per-dimension log-std whose Gaussian entropy meets the
  target entropy. Chosen over maximum likelihood because the expert is deterministic (MLE drives
  the std to its floor and the temperature then jumps at the first online update) and its
  actions saturate at +-1 (atanh(+-1) is infinite).
- Critic: TD regression on demo transitions with the BC actor frozen, so the first online
  actor updates follow a critic that already values the demonstrated behaviour.
- Fine-tuning: ``update(sampler)`` with a ``MixedSampler`` (demo and online transitions in every
  batch). Two guards against the early collapse of the BC actor (docs/design.md, "Agent" and
  "Fine-tuning stability"): ``bc_weight > 0`` adds a TD3+BC-style BC term on the batch's demo
  samples, and ``actor_warmup_updates`` trains the critics alone on the first online data.

All randomness after construction (action noise, batch indices) comes from ``self.generator``,
which ``state_dict`` saves; the networks are initialised from ``config.seed``. CPU only.
"""

import copy
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pipeline.rl.augment import image_error_pairs, rotate_image_errors
from pipeline.rl.buffer import Batch
from pipeline.rl.mount_features import NUM_FEATURES as NUM_MOUNT_FEATURES, MountFeatures
from pipeline.rl.rest_point import at_goal_at_rest

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


@dataclass
class SACConfig:
    obs_dim: int = 5
    """State size, (e_x, e_y, gamma, a(t-1)); the training loop sets it from the env."""
    action_dim: int = 2
    """Action size (v_x, v_y[, v_z]); the training loop sets it from the env."""
    hidden_dim: int = 256
    """Width of the two hidden layers of actor and critics."""
    gamma: float = 0.99
    """Discount per control step (10 Hz)."""
    tau: float = 0.005
    """Polyak rate of the target critics (per critic update)."""
    lr: float = 3e-4
    """Adam learning rate of actor, critics and temperature."""
    batch_size: int = 256
    """Transitions per batch."""
    utd_ratio: int = 4
    """Critic updates per ``update`` call (one actor and temperature update each)."""
    init_alpha: float = 0.05
    """Initial temperature."""
    autotune_alpha: bool = True
    """Learn the temperature toward the target entropy."""
    target_entropy: float | None = None
    """Target policy entropy (nats); None: -action_dim."""
    bc_weight: float = 0.0
    """TD3+BC term on the demo samples of a batch (0: plain SAC); the warm start sets it and refuses
    another value here (``WarmStartConfig.td3_bc_weight`` in rl/train.py)."""
    actor_warmup_updates: int = 200
    """The first ``update`` calls train the critics only."""
    bc_steps: int = 2000
    """Actor pretraining (BC) steps of the warm start."""
    critic_pretrain_steps: int = 3000
    """Critic pretraining steps of the warm start (on demo transitions)."""
    goal_rest_weight: float = 0.0
    """Weight of the goal-rest term of the fine-tuning actor loss: ||tanh(mu(s))||^2 on every batch
    state moved to the goal at rest (errors and a(t-1) set to 0, the score kept), so the actor's
    rest point stays at the goal while Eq. 4 pays nothing below the threshold (rl/rest_point.py).
    0: off; the warm start sets it and refuses another value here (``WarmStartConfig.goal_rest_weight``
    in rl/train.py)."""
    prior_weight: float = 0.0
    """Weight of the prior term of the fine-tuning actor loss: MSE of tanh(mu(s)) to the warm-start
    actor's (frozen by ``keep_prior`` after BC) on the online samples of each batch, where the
    TD3+BC term does not reach. 0: off; the warm start sets it and refuses another value here
    (``WarmStartConfig.prior_weight``)."""
    error_dims: tuple[int, ...] = (0, 1)
    """State entries holding the error to the goal (e_x, e_y[, e_s]); the training loop sets them
    from the env (``servo_state.state_layout``)."""
    previous_action_dims: tuple[int, ...] = (3, 4)
    """State entries holding a(t-1); the training loop sets them from the env."""
    previous_action_noise: float = 0.0
    """Std of the Gaussian noise added to a(t-1) (``previous_action_dims``, then clipped to [-1, 1])
    in every state the actor is trained on (BC, TD3+BC, the Q term); the critics see the state as
    recorded. Against the copycat shortcut: a smooth expert's a(t) is nearly a(t-1), so a cloned
    actor learns to repeat its last action, and a fine-tuned one then runs away with a wrong one
    (docs/design.md, "Fine-tuning on the realistic scenes"). 0: off; the warm start sets it
    and refuses another value here (``WarmStartConfig.previous_action_noise`` in rl/train.py)."""
    e_thresh: float = 0.1
    """Success threshold on ||e|| (normalised); the training loop sets it from the task's E_THRESH."""
    mount_features: bool = False
    """Feed actor and critics the state plus the mount identified in closed form from its history
    (``pipeline.rl.mount_features``; needs a history >= 1; uncalibrated variants; off: the state only)."""
    mount_rotation_augment: bool = False
    """Turn the image errors of every sampled transition (BC, critic and actor batches) by a random
    angle about the image centre, as a random camera mount would (``pipeline.rl.augment``; for the
    uncalibrated variants, where psi is unknown; off: batches as sampled)."""
    seed: int = 0
    """Network initialisation and sampling seed; the training loop sets it from --seed."""


class Sampler(Protocol):
    def sample(self, batch_size: int, generator: torch.Generator) -> Batch: ...


def mlp(in_dim: int, out_dim: int, hidden_dim: int, layer_norm: bool) -> nn.Sequential:
    """Two hidden ReLU layers, optionally with LayerNorm before each activation."""
    layers = []
    for d in (in_dim, hidden_dim):
        layers += [nn.Linear(d, hidden_dim), *([nn.LayerNorm(hidden_dim)] if layer_norm else []), nn.ReLU()]
    return nn.Sequential(*layers, nn.Linear(hidden_dim, out_dim))


def input_features(cfg: SACConfig) -> tuple[nn.Module, int]:
    """(the map from the state to the networks' input, its size): the state itself, or with
    ``mount_features`` the state plus the mount features."""
    if not cfg.mount_features:
        return nn.Identity(), cfg.obs_dim
    return MountFeatures(cfg.error_dims, cfg.previous_action_dims, cfg.action_dim), cfg.obs_dim + NUM_MOUNT_FEATURES


class Actor(nn.Module):
    def __init__(self, cfg: SACConfig):
        super().__init__()
        self.features, in_dim = input_features(cfg)
        self.net = mlp(in_dim, 2 * cfg.action_dim, cfg.hidden_dim, layer_norm=False)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Pre-tanh mean and log-std, the log-std squashed into [LOG_STD_MIN, LOG_STD_MAX]."""
        mean, log_std = self.net(self.features(obs)).chunk(2, dim=-1)
        return mean, LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)


class EnsembleMLP(nn.Module):
    """``len(members)`` MLPs of ``mlp``'s shape (with LayerNorm) evaluated together: each linear layer
    is one batched matrix product (``torch.baddbmm``) over the members' stacked weights, (members,
    out, in) as ``nn.Linear`` keeps them. Built from the members themselves, so a seed gives the same
    networks as separate modules."""

    def __init__(self, members: list[nn.Sequential]):
        super().__init__()
        first, n = members[0], len(members)
        linear = [i for i, m in enumerate(first) if isinstance(m, nn.Linear)]
        norm = [i for i, m in enumerate(first) if isinstance(m, nn.LayerNorm)]
        groups = {"weights": [f"{i}.weight" for i in linear], "biases": [f"{i}.bias" for i in linear],
                  "norm_weights": [f"{i}.weight" for i in norm], "norm_biases": [f"{i}.bias" for i in norm]}
        self.sources = [name for names in groups.values() for name in names]
        """Per parameter of this module, in ``parameters()`` order: the member parameter it stacks."""
        params = [dict(member.named_parameters()) for member in members]
        for group, names in groups.items():
            setattr(self, group, nn.ParameterList(
                nn.Parameter(torch.stack([p[name].detach() for p in params])
                             .reshape(n, *ensemble_shape(group, params[0][name]))) for name in names))

    def forward(self, x: Tensor) -> Tensor:
        """(B, in) -> (members, B, out)."""
        h = x.expand(len(self.weights[0]), *x.shape)
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(bias, h, weight.transpose(1, 2))
            if i < len(self.norm_weights):  # LayerNorm per member: its fused affine kernel beats norm + addcmul
                h = torch.stack([F.layer_norm(member, member.shape[-1:], w, b)
                                 for member, w, b in zip(h, self.norm_weights[i], self.norm_biases[i])]).relu_()
        return h


def ensemble_shape(group: str, member_param: Tensor) -> tuple[int, ...]:
    """Shape per member of an ``EnsembleMLP`` parameter: weights as they are, biases (1, out) to
    broadcast over the batch, norm parameters (features,)."""
    return (1, -1) if group == "biases" else tuple(member_param.shape)


class TwinCritic(nn.Module):
    def __init__(self, cfg: SACConfig):
        super().__init__()
        self.features, in_dim = input_features(cfg)
        self.qs = EnsembleMLP([mlp(in_dim + cfg.action_dim, 1, cfg.hidden_dim, layer_norm=True) for _ in range(2)])

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        """(2, B) Q-values."""
        return self.qs(torch.cat([self.features(obs), action], dim=-1)).squeeze(-1)


def from_separate_critics(state: dict) -> dict:
    """An agent ``state_dict`` of the older layout, twin critics as two ``nn.Sequential`` (keys
    ``qs.0.*``, ``qs.1.*``), in ``EnsembleMLP``'s: critic and target weights and the critic optimiser's
    Adam moments stacked member by member (parameters after the critics', e.g. the pixel encoder's,
    keep their order), every optimiser on the fused kernel."""
    cfg = SACConfig(**state["config"])
    member = mlp(input_features(cfg)[1] + cfg.action_dim, 1, cfg.hidden_dim, layer_norm=True)
    names = [name for name, _ in member.named_parameters()]
    ensemble = EnsembleMLP([member, member])
    shapes = [(f"qs.{name}", p.shape) for name, p in ensemble.named_parameters()]
    sources = [[k * len(names) + names.index(source) for k in range(2)] for source in ensemble.sources]
    state = dict(state)
    for key in ("critic", "critic_target"):
        old = state[key]
        state[key] = {k: v for k, v in old.items() if not k.startswith("qs.")} | {
            new: torch.stack([old[f"qs.{k}.{source}"] for k in range(2)]).reshape(shape)
            for (new, shape), source in zip(shapes, ensemble.sources)}
    opt = state["critic_opt"]
    moments = {j: {name: value if name == "step" else torch.stack([opt["state"][i][name] for i in pair]).reshape(shape)
                   for name, value in opt["state"][pair[0]].items()}
               for j, ((_, shape), pair) in enumerate(zip(shapes, sources)) if pair[0] in opt["state"]}
    moments |= {i - len(names): value for i, value in opt["state"].items() if i >= 2 * len(names)}
    n_params = sum(len(group["params"]) for group in opt["param_groups"]) - len(names)
    state["critic_opt"] = {"state": moments,
                           "param_groups": [opt["param_groups"][0] | {"params": list(range(n_params))}]}
    for key in ("actor_opt", "critic_opt", "alpha_opt"):
        state[key] = state[key] | {"param_groups": [group | {"fused": True} for group in state[key]["param_groups"]]}
    return state


def adam(params, lr: float) -> torch.optim.Adam:
    """Adam with its fused kernel (one C++ call per step for all parameters instead of a Python
    loop over them; the same update to float rounding)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def sample_tanh_gaussian(mean: Tensor, log_std: Tensor, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Reparameterised action tanh(u), u ~ N(mean, std), and its log-density (B,)."""
    noise = torch.randn(mean.shape, generator=generator)
    u = torch.addcmul(mean, log_std.exp(), noise)
    gaussian = -0.5 * noise.square() - log_std - 0.5 * math.log(2 * math.pi)
    log_det_tanh = 2 * (math.log(2) - u - F.softplus(-2 * u))  # log(1 - tanh(u)^2), stable
    return torch.tanh(u), (gaussian - log_det_tanh).sum(-1)


class SACAgent:
    """SAC learner and policy. See the package docstring for the call sequence."""

    def __init__(self, cfg: SACConfig):
        self.cfg = cfg
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            self.actor, self.critic = Actor(cfg), TwinCritic(cfg)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), requires_grad=True)
        self.target_entropy = -cfg.action_dim if cfg.target_entropy is None else cfg.target_entropy
        # Per-dimension log-std of a Gaussian whose entropy is the target entropy (BC's std target).
        self.bc_log_std = self.target_entropy / cfg.action_dim - 0.5 * math.log(2 * math.pi * math.e)
        self.actor_opt = adam(self.actor.parameters(), cfg.lr)
        self.critic_opt = adam(self.critic.parameters(), cfg.lr)
        self.alpha_opt = adam([self.log_alpha], cfg.lr)
        self._polyak_pairs = (list(self.critic_target.parameters()), list(self.critic.parameters()))
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.counters = {"bc_steps": 0, "critic_pretrain_steps": 0, "updates": 0, "critic_updates": 0}
        self.rotated_pairs = image_error_pairs(cfg.error_dims, cfg.action_dim) if cfg.mount_rotation_augment else None
        self.prior_actor: nn.Module | None = None

    def keep_prior(self) -> None:
        """Freeze a copy of the actor as it is now (after BC) as the prior term's reference."""
        self.prior_actor = copy.deepcopy(self.actor).requires_grad_(False)

    @property
    def alpha(self) -> float:
        return self.log_alpha.exp().item()

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def act(self, state: Tensor | np.ndarray, deterministic: bool = False) -> Tensor | np.ndarray:
        """Actions in [-1, 1] for states (N, obs_dim) or (obs_dim,); numpy in gives numpy out, a
        tensor gives a tensor on its device (the networks run on the CPU)."""
        obs = torch.as_tensor(state, dtype=torch.float32)
        mean, log_std = self.actor(obs.cpu())
        action = torch.tanh(mean) if deterministic else sample_tanh_gaussian(mean, log_std, self.generator)[0]
        return action.numpy() if isinstance(state, np.ndarray) else action.to(obs.device)

    def act_on(self, obs: dict, deterministic: bool = False) -> Tensor:
        """``act`` on the env's observation dict: the policy input is ``obs["state"]`` (image agents
        override this, see ``pipeline.rl.drq``)."""
        return self.act(obs["state"], deterministic)

    # ------------------------------------------------------------------ losses
    @torch.no_grad()
    def td_target(self, batch: Batch) -> Tensor:
        """r + gamma * (1 - terminated) * (min_i Q'_i(s', a') - alpha * log pi(a'|s')), a' ~ pi(s'),
        r = the batch's (env) reward."""
        next_action, next_log_prob = sample_tanh_gaussian(*self.actor(batch.next_obs), self.generator)
        soft_value = self.critic_target(batch.next_obs, next_action).amin(0) - self.log_alpha.exp() * next_log_prob
        return torch.addcmul(batch.reward, 1.0 - batch.terminated, soft_value, value=self.cfg.gamma)

    def critic_loss(self, batch: Batch) -> Tensor:
        """Sum over the twin critics of the mean squared TD error."""
        q = self.critic(batch.obs, batch.action)
        return F.mse_loss(q, self.td_target(batch).expand_as(q)) * len(q)

    def actor_input(self, obs: Tensor) -> Tensor:
        """The state the actor is trained on: ``obs`` with ``previous_action_noise`` on a(t-1)."""
        if self.cfg.previous_action_noise == 0:
            return obs
        dims = list(self.cfg.previous_action_dims)
        noisy = obs.clone()
        noise = torch.randn(obs.shape[0], len(dims), generator=self.generator) * self.cfg.previous_action_noise
        noisy[:, dims] = (obs[:, dims] + noise).clamp(-1.0, 1.0)
        return noisy

    def bc_loss(self, obs: Tensor, action: Tensor) -> Tensor:
        """MSE of the deterministic action to the demo action, plus log-std pulled to ``bc_log_std``."""
        mean, log_std = self.actor(self.actor_input(obs))
        return F.mse_loss(torch.tanh(mean), action) + ((log_std - self.bc_log_std) ** 2).mean()

    def actor_loss(self, batch: Batch) -> tuple[Tensor, Tensor]:
        """E[alpha * log pi(a|s) - min_i Q_i(s, a)], and log pi (detached). With ``bc_weight > 0``
        (TD3+BC, Fujimoto & Gu 2021): that term / mean|Q| + bc_weight * BC MSE on the demo samples.
        With ``goal_rest_weight > 0``: + goal_rest_weight * mean ||tanh(mu)||^2 at the goal at rest."""
        actor_input = self.actor_input(batch.obs)
        mean, log_std = self.actor(actor_input)
        action, log_prob = sample_tanh_gaussian(mean, log_std, self.generator)
        q = self.critic(batch.obs, action).min(0).values
        loss = (self.alpha * log_prob - q).mean()
        if self.cfg.bc_weight > 0 and batch.is_demo.any():
            demo = batch.is_demo
            bc = F.mse_loss(torch.tanh(mean[demo]), batch.action[demo])
            loss = loss / q.abs().mean().detach() + self.cfg.bc_weight * bc
        if self.cfg.goal_rest_weight > 0:
            rest = at_goal_at_rest(batch.obs, self.cfg.error_dims, self.cfg.previous_action_dims)
            loss = loss + self.cfg.goal_rest_weight * torch.tanh(self.actor(rest)[0]).pow(2).sum(-1).mean()
        online = ~batch.is_demo
        if self.cfg.prior_weight > 0 and online.any():
            if self.prior_actor is None:
                raise RuntimeError("prior_weight > 0 needs keep_prior() after the warm start's BC")
            with torch.no_grad():
                prior = torch.tanh(self.prior_actor(actor_input[online])[0])
            loss = loss + self.cfg.prior_weight * F.mse_loss(torch.tanh(mean[online]), prior)
        return loss, log_prob.detach()

    def alpha_loss(self, log_prob: Tensor) -> Tensor:
        """-log_alpha * (log pi + target_entropy): alpha rises while the entropy is below target."""
        return -(self.log_alpha * (log_prob + self.target_entropy)).mean()

    # ------------------------------------------------------------------ training
    @staticmethod
    def _step(optimizer: torch.optim.Optimizer, loss: Tensor) -> float:
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        return loss.item()

    def _critic_update(self, batch: Batch) -> Tensor:
        """One critic step and the targets' Polyak step; the loss (detached, no sync)."""
        loss = self.critic_loss(batch)
        self.critic_opt.zero_grad()
        loss.backward()
        self.critic_opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(*self._polyak_pairs, self.cfg.tau)
        self.counters["critic_updates"] += 1
        return loss.detach()

    def sample(self, sampler: Sampler) -> Batch:
        """One training batch from ``sampler`` (rotation augmented with ``mount_rotation_augment``)."""
        batch = sampler.sample(self.cfg.batch_size, self.generator)
        if self.rotated_pairs is None:
            return batch
        return rotate_image_errors(batch, self.rotated_pairs, self.generator)

    def update(self, sampler: Sampler) -> dict[str, float]:
        """One SAC step: ``utd_ratio`` critic updates on fresh batches, then one actor and one
        temperature update on the last batch. Returns the losses and alpha."""
        for _ in range(self.cfg.utd_ratio):
            batch = self.sample(sampler)
            critic_loss = self._critic_update(batch)
        info = {"critic_loss": critic_loss.item()}
        self.counters["updates"] += 1
        if self.counters["updates"] <= self.cfg.actor_warmup_updates:
            return info
        self.critic.requires_grad_(False)  # the actor's step needs dQ/da, not the critics' weight gradients
        try:
            actor_loss, log_prob = self.actor_loss(batch)
        finally:
            self.critic.requires_grad_(True)
        info |= {"actor_loss": self._step(self.actor_opt, actor_loss), "entropy": -log_prob.mean().item()}
        if self.cfg.autotune_alpha:
            info["alpha_loss"] = self._step(self.alpha_opt, self.alpha_loss(log_prob))
        info["alpha"] = self.alpha
        return info

    def pretrain_actor(self, demos: Sampler) -> float:
        """Behaviour cloning for ``bc_steps`` steps, with its own Adam (so the fine-tuning optimiser
        starts without BC-scaled moments). Returns the final BC loss."""
        optimizer = adam(self.actor.parameters(), self.cfg.lr)
        for _ in range(self.cfg.bc_steps):
            batch = self.sample(demos)
            loss = self._step(optimizer, self.bc_loss(batch.obs, batch.action))
            self.counters["bc_steps"] += 1
        return loss

    def pretrain_critic(self, demos: Sampler) -> float:
        """``critic_pretrain_steps`` critic updates on demo transitions, actor and alpha frozen.
        Returns the final critic loss."""
        for _ in range(self.cfg.critic_pretrain_steps):
            loss = self._critic_update(self.sample(demos))
            self.counters["critic_pretrain_steps"] += 1
        return loss.item()

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        """Everything needed to continue bit-for-bit: config, networks, optimisers, alpha, counters, RNG."""
        return {"config": asdict(self.cfg), "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(), "log_alpha": self.log_alpha.detach().clone(),
                "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
                "alpha_opt": self.alpha_opt.state_dict(), "generator": self.generator.get_state(),
                "counters": dict(self.counters),
                **({"prior_actor": self.prior_actor.state_dict()} if self.prior_actor is not None else {})}

    @classmethod
    def from_state_dict(cls, state: dict, **init_kwargs) -> "SACAgent":
        """The agent of ``state_dict``; ``init_kwargs`` go to the constructor of a subclass."""
        if "qs.0.0.weight" in state["critic"]:  # saved before the twin critics were one ensemble
            state = from_separate_critics(state)
        agent = cls(SACConfig(**state["config"]), **init_kwargs)
        for name in ("actor", "critic", "critic_target", "actor_opt", "critic_opt", "alpha_opt"):
            getattr(agent, name).load_state_dict(state[name])
        with torch.no_grad():
            agent.log_alpha.copy_(state["log_alpha"])
        agent.generator.set_state(state["generator"])
        agent.counters = dict(state["counters"])
        if "prior_actor" in state:
            agent.keep_prior()
            agent.prior_actor.load_state_dict(state["prior_actor"])
        return agent

    def save(self, path: str | Path) -> None:
        torch.save(self.state_dict(), path)

    @classmethod
    def load(cls, path: str | Path) -> "SACAgent":
        """An agent from ``agent.pt`` / ``agent_bc.pt``, or from a run's ``checkpoint.pt`` (which nests
        the agent under ``"agent"`` beside the replay buffer and logs)."""
        state = torch.load(path, weights_only=True)
        state = state["agent"] if "agent" in state and "config" not in state else state
        if "encoder" in state and cls is SACAgent:
            raise ValueError(f"{path} is a pixel agent (train_sac.py --agent pixels); load it with "
                             "pipeline.rl.drq.PixelSACAgent.load - evaluate.py --checkpoint takes state agents only, "
                             "the pixel run's own eval.csv / final_eval.json hold its held-out evaluation")
        return cls.from_state_dict(state)
