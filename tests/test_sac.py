"""SAC, warm start, replay buffers and the LeRobot demo loader (pipeline/rl)."""

import numpy as np
import pytest
import torch

from pipeline.rl.buffer import MixedSampler, ReplayBuffer
from pipeline.rl.sac import EnsembleMLP, SACAgent, SACConfig, mlp

# Fast networks where width does not matter; the plain SAC update (no actor warm-up, no BC term).
SMALL = dict(hidden_dim=64, batch_size=128, actor_warmup_updates=0, bc_weight=0.0)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def random_buffer(n: int, seed: int = 0, is_demo: bool = False, fill: float | None = None) -> ReplayBuffer:
    g = torch.Generator().manual_seed(seed)
    obs = torch.full((n, 5), fill) if fill is not None else torch.rand(n, 5, generator=g) * 2 - 1
    return ReplayBuffer.from_arrays(obs, torch.rand(n, 2, generator=g) * 2 - 1, -torch.ones(n),
                                    torch.rand(n, 5, generator=g) * 2 - 1, (torch.rand(n, generator=g) < 0.1).float(),
                                    is_demo=is_demo)


class FixedBatch:
    def __init__(self, batch):
        self.batch = batch

    def sample(self, batch_size, generator):
        return self.batch


def linear_expert(obs):
    return np.clip(3.0 * obs[..., :2], -1.0, 1.0)


def expert_demos(n: int, seed: int = 0) -> ReplayBuffer:
    """States uniform over the state box, actions a = clip(3 e) (one-step transitions, next_obs unused)."""
    obs = np.random.default_rng(seed).uniform(-1, 1, (n, 5)).astype(np.float32)
    return ReplayBuffer.from_arrays(obs, linear_expert(obs), -np.ones(n), obs, np.zeros(n), is_demo=True)


# ---------------------------------------------------------------------- buffers
def test_buffer_wraps_around_and_keeps_newest():
    buffer = ReplayBuffer(capacity=4, obs_dim=5, action_dim=2)
    for k in range(3):
        buffer.add_batch(np.full((2, 5), k), np.zeros((2, 2)), [k, k], np.zeros((2, 5)), [0, 1])
    assert len(buffer) == 4
    assert sorted(buffer.reward.tolist()) == [1, 1, 2, 2]
    buffer.add_batch(np.arange(30).reshape(6, 5), np.zeros((6, 2)), np.arange(6), np.zeros((6, 5)), np.zeros(6))
    assert sorted(buffer.reward.tolist()) == [2, 3, 4, 5]
    restored = ReplayBuffer.from_state_dict(buffer.state_dict())
    restored.add_batch(np.zeros((1, 5)), np.zeros((1, 2)), [9], np.zeros((1, 5)), [0])
    buffer.add_batch(np.zeros((1, 5)), np.zeros((1, 2)), [9], np.zeros((1, 5)), [0])
    assert torch.equal(restored.reward, buffer.reward)


@pytest.mark.parametrize("fraction", [0.0, 0.25, 0.5, 1.0])
def test_mixed_sampler_draws_configured_fraction(fraction):
    demo, online = random_buffer(100, is_demo=True, fill=1.0), random_buffer(100, seed=1, fill=-1.0)
    batch = MixedSampler(demo, online, fraction).sample(256, torch.Generator().manual_seed(0))
    n_demo = round(fraction * 256)
    assert int(batch.is_demo.sum()) == n_demo
    assert torch.all(batch.obs[batch.is_demo] == 1.0) and torch.all(batch.obs[~batch.is_demo] == -1.0)


def test_mixed_sampler_uses_demos_only_while_online_is_empty():
    batch = MixedSampler(random_buffer(10, is_demo=True), ReplayBuffer(10, 5, 2)).sample(32, torch.Generator())
    assert batch.is_demo.all()


# ---------------------------------------------------------------------- SAC losses
def test_terminated_transitions_do_not_bootstrap():
    agent = SACAgent(SACConfig(**SMALL))
    batch = random_buffer(64).sample(64, torch.Generator().manual_seed(0))
    done = batch._replace(terminated=torch.ones(64))
    assert torch.equal(agent.td_target(done), done.reward)
    assert torch.equal(agent.td_target(done._replace(next_obs=batch.next_obs + 5)), done.reward)
    alive = batch._replace(terminated=torch.zeros(64))
    assert not torch.allclose(agent.td_target(alive), alive.reward)


def test_td_target_uses_the_smaller_twin():
    agent = SACAgent(SACConfig(**SMALL))
    batch = random_buffer(64).sample(64, torch.Generator().manual_seed(0))._replace(terminated=torch.zeros(64))
    state, targets = agent.generator.get_state(), []
    for _ in range(2):  # lift twin 1 by 100, then by 100 more: the min (twin 0) ignores it
        with torch.no_grad():
            agent.critic_target.qs.biases[-1][1] += 100.0
        agent.generator.set_state(state)
        targets.append(agent.td_target(batch))
    assert torch.allclose(targets[0], targets[1])


def test_critic_loss_falls_on_a_fixed_batch():
    agent = SACAgent(SACConfig(**SMALL, utd_ratio=1))
    fixed = FixedBatch(random_buffer(128).sample(128, torch.Generator().manual_seed(0)))
    before = agent.critic_loss(fixed.batch).item()
    for _ in range(50):
        agent.update(fixed)
    assert agent.critic_loss(fixed.batch).item() < 0.5 * before


def test_batched_twin_critics_equal_two_separate_critics():
    """Q values, TD loss and gradients of the stacked ensemble equal those of two plain MLPs with the same
    weights, the loss written out here as the sum over the twins of the mean squared TD error."""
    torch.manual_seed(0)
    agent = SACAgent(SACConfig(**SMALL))
    members = [mlp(7, 1, 64, layer_norm=True) for _ in range(2)]
    agent.critic.qs = EnsembleMLP(members)
    batch = random_buffer(128).sample(128, torch.Generator().manual_seed(0))
    state = agent.generator.get_state()
    target = agent.td_target(batch)
    agent.generator.set_state(state)
    x = torch.cat([batch.obs, batch.action], -1)
    q = torch.stack([member(x).squeeze(-1) for member in members])
    assert torch.allclose(agent.critic(batch.obs, batch.action), q, atol=1e-6)
    reference = sum(((q_k - target) ** 2).mean() for q_k in q)
    loss = agent.critic_loss(batch)
    assert torch.allclose(loss, reference, rtol=1e-6)
    reference.backward()
    loss.backward()
    ensemble = agent.critic.qs
    for (name, param), source in zip(ensemble.named_parameters(), ensemble.sources):
        for k, member in enumerate(members):
            grad = dict(member.named_parameters())[source].grad
            assert torch.allclose(param.grad[k].reshape(grad.shape), grad, atol=1e-6), (name, k)


def test_a_checkpoint_with_separate_critics_loads_into_the_ensemble(tmp_path):
    """Older checkpoints hold the twins as two ``nn.Sequential`` (keys ``qs.0.*``, ``qs.1.*``) and an Adam
    over their 20 tensors: they load with the same Q values and the Adam moments stacked in place."""
    torch.manual_seed(0)
    agent = SACAgent(SACConfig(**SMALL))
    members = [mlp(7, 1, 64, layer_norm=True) for _ in range(2)]
    old_opt = torch.optim.Adam([p for m in members for p in m.parameters()], lr=3e-4)
    x = torch.randn(32, 7)
    sum(m(x).pow(2).mean() for m in members).backward()
    old_opt.step()
    separate = {f"qs.{k}.{name}": p.detach() for k, m in enumerate(members) for name, p in m.state_dict().items()}
    state = agent.state_dict() | {"critic": separate, "critic_target": separate, "critic_opt": old_opt.state_dict()}
    torch.save(state, tmp_path / "old.pt")
    loaded = SACAgent.load(tmp_path / "old.pt")
    q = torch.stack([m(x).squeeze(-1) for m in members])
    assert torch.allclose(loaded.critic(x[:, :5], x[:, 5:]), q, atol=1e-6)
    assert torch.allclose(loaded.critic_target(x[:, :5], x[:, 5:]), q, atol=1e-6)
    first_weight = loaded.critic.qs.weights[0]
    for k, member in enumerate(members):
        moment = old_opt.state[member[0].weight]["exp_avg"]
        assert torch.equal(loaded.critic_opt.state[first_weight]["exp_avg"][k], moment)
    loaded.update(random_buffer(256))  # and it trains on


def test_target_critics_follow_by_polyak_averaging():
    agent = SACAgent(SACConfig(**SMALL, utd_ratio=1, tau=0.1))
    target = [p.clone() for p in agent.critic_target.parameters()]
    agent.update(random_buffer(256))
    for old, new, online in zip(target, agent.critic_target.parameters(), agent.critic.parameters()):
        assert torch.allclose(new, 0.9 * old + 0.1 * online)
    assert not all(torch.equal(old, new) for old, new in zip(target, agent.critic_target.parameters()))


@pytest.mark.parametrize("target_entropy, rises", [(5.0, True), (-20.0, False)])
def test_temperature_moves_towards_target_entropy(target_entropy, rises):
    agent = SACAgent(SACConfig(**SMALL, target_entropy=target_entropy))
    alpha = agent.alpha
    buffer = random_buffer(256)
    for _ in range(5):
        agent.update(buffer)
    assert (agent.alpha > alpha) == rises


def test_same_seed_gives_same_agent():
    buffer = random_buffer(256)
    a, b = SACAgent(SACConfig(**SMALL, seed=3)), SACAgent(SACConfig(**SMALL, seed=3))
    for _ in range(3):
        assert a.update(buffer) == b.update(buffer)
    assert torch.equal(a.act(buffer.obs[:8]), b.act(buffer.obs[:8]))


# ---------------------------------------------------------------------- warm start, act, checkpoints
def test_bc_pretraining_imitates_a_linear_expert():
    agent = SACAgent(SACConfig(bc_steps=1500))
    agent.pretrain_actor(expert_demos(4096))
    test_obs = np.random.default_rng(1).uniform(-1, 1, (1000, 5)).astype(np.float32)
    action = agent.act(test_obs, deterministic=True)
    assert isinstance(action, np.ndarray) and action.shape == (1000, 2)
    assert np.abs(action - linear_expert(test_obs)).mean() < 0.05
    _, log_std = agent.actor(torch.as_tensor(test_obs))
    assert abs(log_std.mean().item() - agent.bc_log_std) < 0.1


def test_previous_action_noise_stops_the_clone_copying_its_last_action():
    """Smooth-expert demos: a(t-1) (state entries 3, 4) is nearly the label a = clip(3 e), so a plain
    clone may copy it. Probed with a(t-1) opposite to the expert's action, the plain clone follows
    a(t-1); with ``previous_action_noise`` it follows the error."""
    rng = np.random.default_rng(0)
    obs = rng.uniform(-0.3, 0.3, (4096, 5)).astype(np.float32)
    action = linear_expert(obs)
    obs[:, 3:] = np.clip(action + rng.normal(0, 0.05, action.shape), -1, 1)
    demos = ReplayBuffer.from_arrays(obs, action, -np.ones(4096), obs, np.zeros(4096), is_demo=True)
    probe = rng.uniform(-0.3, 0.3, (512, 5)).astype(np.float32)
    probe[:, 3:] = -linear_expert(probe)
    miss = {}
    for noise in (0.0, 0.5):
        agent = SACAgent(SACConfig(**{**SMALL, "bc_steps": 1500, "previous_action_noise": noise}))
        agent.pretrain_actor(demos)
        miss[noise] = float(np.abs(agent.act(probe, deterministic=True) - linear_expert(probe)).mean())
    assert miss[0.5] < 0.15 and miss[0.0] > 2 * miss[0.5]


def test_previous_action_noise_touches_a_prev_only():
    state = torch.rand(64, 5) * 2 - 1
    plain = SACAgent(SACConfig(**SMALL))
    assert plain.actor_input(state) is state
    noisy = SACAgent(SACConfig(**SMALL, previous_action_noise=0.5)).actor_input(state)
    assert torch.equal(noisy[:, :3], state[:, :3])
    assert (noisy[:, 3:] - state[:, 3:]).abs().mean() > 0.2 and noisy[:, 3:].abs().max() <= 1.0


REST = np.array([0.02, -0.01], dtype=np.float32)
"""The rest point of a biased expert, normalised (2.6 px, -1.3 px)."""


@pytest.fixture(scope="module")
def biased_clone() -> dict:
    """The state of an actor cloned from a = clip(3 (e - REST)): it servoes to REST instead of the goal.
    Cloned once for the module (BC reads neither the goal-rest nor the prior weight)."""
    obs = np.random.default_rng(0).uniform(-0.2, 0.2, (4096, 5)).astype(np.float32)
    action = np.clip(3.0 * (obs[:, :2] - REST), -1.0, 1.0)
    agent = SACAgent(SACConfig(**{**SMALL, "bc_steps": 1500}))
    agent.pretrain_actor(ReplayBuffer.from_arrays(obs, action, -np.ones(4096), obs, np.zeros(4096), is_demo=True))
    return agent.state_dict()


def biased_bc_agent(clone: dict, **config) -> SACAgent:
    """The biased clone with ``config`` changed: what cloning with that config gives, bit for bit."""
    return SACAgent.from_state_dict({**clone, "config": {**clone["config"], **config}})


def test_rest_error_finds_the_actors_rest_point_and_the_trim_removes_it(biased_clone):
    from pipeline.rl.rest_point import TrimmedPolicy, gain_at_rest, rest_error

    agent = biased_bc_agent(biased_clone)
    states = torch.as_tensor(np.random.default_rng(1).uniform(-0.2, 0.2, (64, 5)).astype(np.float32))
    assert np.allclose(rest_error(agent, states).numpy(), REST, atol=0.003)
    assert np.allclose(gain_at_rest(agent, states).mean(0).numpy(), 3.0 * np.eye(2), atol=0.5)  # the expert's gain
    at_goal = torch.zeros(1, 5)
    at_goal[0, 2] = 0.1  # a score; error and a(t-1) zero
    plain = agent.act(at_goal.numpy(), deterministic=True)[0]
    trimmed = TrimmedPolicy(agent)({"state": at_goal})[0].numpy()
    assert np.allclose(plain, -3.0 * REST, atol=0.01)  # commands motion at the goal
    assert np.abs(trimmed).max() < 0.005  # stops there


def test_goal_rest_term_pulls_the_rest_point_to_the_goal(biased_clone):
    from pipeline.rl.rest_point import rest_error

    states = torch.as_tensor(np.random.default_rng(1).uniform(-0.2, 0.2, (256, 5)).astype(np.float32))
    batch = random_buffer(256).sample(256, torch.Generator().manual_seed(0))
    drift = {}
    for weight in (0.0, 10.0):
        agent = biased_bc_agent(biased_clone, goal_rest_weight=weight)
        for _ in range(100):
            agent._step(agent.actor_opt, agent.actor_loss(batch)[0])
        drift[weight] = float(torch.linalg.norm(rest_error(agent, states), dim=-1).median())
    assert drift[10.0] < 0.3 * np.linalg.norm(REST) and drift[10.0] < 0.5 * drift[0.0]


def test_prior_term_keeps_the_actor_near_the_clone_on_online_states(biased_clone):
    """A random critic pulls the fine-tuned actor anywhere on online states; the prior term holds it
    near the BC actor there."""
    states = torch.as_tensor(np.random.default_rng(1).uniform(-0.2, 0.2, (256, 5)).astype(np.float32))
    batch = random_buffer(256).sample(256, torch.Generator().manual_seed(0))
    drift = {}
    for weight in (0.0, 10.0):
        agent = biased_bc_agent(biased_clone, prior_weight=weight)
        agent.keep_prior()
        for _ in range(100):
            agent._step(agent.actor_opt, agent.actor_loss(batch)[0])
        with torch.no_grad():
            moved = torch.tanh(agent.actor(states)[0]) - torch.tanh(agent.prior_actor(states)[0])
        drift[weight] = float(moved.abs().mean())
    assert drift[0.0] > 0.05 and drift[10.0] < 0.3 * drift[0.0]


def test_prior_term_needs_a_kept_prior_and_survives_a_checkpoint(tmp_path):
    batch = random_buffer(64).sample(64, torch.Generator().manual_seed(0))
    agent = SACAgent(SACConfig(**SMALL, prior_weight=1.0))
    with pytest.raises(RuntimeError, match="keep_prior"):
        agent.actor_loss(batch)
    agent.keep_prior()
    agent._step(agent.actor_opt, agent.actor_loss(batch)[0])
    agent.save(tmp_path / "agent.pt")
    loaded = SACAgent.load(tmp_path / "agent.pt")
    assert all(torch.equal(a, b) for a, b in zip(agent.prior_actor.state_dict().values(),
                                                 loaded.prior_actor.state_dict().values()))
    first = lambda module: next(iter(module.parameters()))
    assert not torch.equal(first(loaded.prior_actor), first(loaded.actor))  # the actor moved, the prior did not


def test_critic_pretraining_fits_demo_returns():
    """One-step episodes with reward -1: the pretrained Q of demo actions is -1 everywhere."""
    agent = SACAgent(SACConfig(**SMALL, critic_pretrain_steps=300))
    demos = expert_demos(512)
    demos.terminated[:] = 1.0
    actor = {k: v.clone() for k, v in agent.actor.state_dict().items()}
    agent.pretrain_critic(demos)
    assert (agent.critic(demos.obs, demos.action) + 1).abs().mean() < 0.05
    assert all(torch.equal(v, agent.actor.state_dict()[k]) for k, v in actor.items())  # actor frozen


def test_checkpoint_round_trip(tmp_path):
    buffer = random_buffer(256)
    agent = SACAgent(SACConfig(**SMALL, seed=1))
    for _ in range(3):
        agent.update(buffer)
    agent.save(tmp_path / "agent.pt")
    loaded = SACAgent.load(tmp_path / "agent.pt")
    obs = buffer.obs[:16]
    assert torch.equal(agent.act(obs, deterministic=True), loaded.act(obs, deterministic=True))
    assert torch.equal(agent.act(obs), loaded.act(obs))  # same RNG state too
    assert agent.update(buffer) == loaded.update(buffer)  # and the same optimiser state
    assert agent.counters == loaded.counters


# ---------------------------------------------------------------------- demos from LeRobot
def test_transitions_from_frames_handles_episode_ends():
    from pipeline.rl.demos import transitions_from_frames

    # Episodes 0 (success, 3 frames), 1 (time-limit truncation, 2 frames), 2 (failure, 1 frame), shuffled.
    episode = np.array([0, 0, 0, 1, 1, 2])
    frame = np.array([0, 1, 2, 0, 1, 0])
    done = np.array([0, 0, 1, 0, 1, 1], bool)
    truncated = np.array([0, 0, 0, 0, 1, 0], bool)
    ids = np.arange(6, dtype=np.float32)
    state = np.stack([ids, ids, ids, 100 + ids, 100 + ids], 1)  # s = (e, gamma, executed a(t-1))
    recorded = -ids[:, None].repeat(2, 1)  # the clean labels
    perm = np.random.default_rng(0).permutation(6)
    columns = state[perm], recorded[perm], -ids[perm], done[perm], truncated[perm], episode[perm], frame[perm]
    t = transitions_from_frames(*columns)
    assert t["obs"][:, 0].tolist() == [0, 1, 2, 3, 5]  # episode 1's last frame is dropped
    assert t["next_obs"][:, 0].tolist() == [1, 2, 2, 4, 5]
    assert t["terminated"].tolist() == [0, 0, 1, 0, 1]
    assert t["reward"].tolist() == [0, -1, -2, -3, -5]
    assert t["action"][:, 0].tolist() == [101, 102, -2, 104, -5]  # from s(t+1), else the label
    assert transitions_from_frames(*columns, actions="recorded")["action"][:, 0].tolist() == [0, -1, -2, -3, -5]


def test_demo_buffer_reads_a_lerobot_dataset(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from pipeline.rl.demos import demo_buffer

    scalar = {"shape": (1,), "names": None}
    features = {"observation.state": {"dtype": "float32", "shape": (5,), "names": None},
                "action": {"dtype": "float32", "shape": (2,), "names": None},
                "next.reward": {"dtype": "float32", **scalar}, "next.done": {"dtype": "bool", **scalar},
                "next.success": {"dtype": "bool", **scalar}, "next.truncated": {"dtype": "bool", **scalar}}
    root = tmp_path / "demos"
    dataset = LeRobotDataset.create("local/demos", fps=10, features=features, root=root, use_videos=False)
    for episode, (length, truncated) in enumerate([(4, False), (3, True)]):
        for t in range(length):
            last = t == length - 1
            dataset.add_frame({"observation.state": np.full(5, 10 * episode + t, np.float32),
                               "action": np.full(2, t, np.float32), "next.reward": np.array([-1.0], np.float32),
                               "next.done": np.array([last]), "next.success": np.array([last and not truncated]),
                               "next.truncated": np.array([last and truncated]), "task": "servo"})
        dataset.save_episode()
    dataset.finalize()

    buffer = demo_buffer(root)
    assert buffer.is_demo and len(buffer) == 4 + 2
    assert buffer.obs[:, 0].tolist() == [0, 1, 2, 3, 10, 11]
    assert buffer.next_obs[:, 0].tolist() == [1, 2, 3, 3, 11, 12]
    assert buffer.terminated.tolist() == [0, 0, 0, 1, 0, 0]
    assert buffer.action[:, 0].tolist() == [1, 2, 3, 3, 11, 12]  # executed: a(t-1) of s(t+1)
    assert demo_buffer(root, actions="recorded").action[:, 0].tolist() == [0, 1, 2, 3, 0, 1]
    heldout = buffer.rows(slice(4, None))  # history_bc.py --holdout: the later episodes
    assert heldout.is_demo and heldout.obs[:, 0].tolist() == [10, 11] and heldout.next_obs[:, 0].tolist() == [11, 12]
    assert buffer.rows(slice(0, 4)).terminated.tolist() == [0, 0, 0, 1]


# ---------------------------------------------------------------------- RL sanity on a point mass
class PointMassServo:
    """e' = e - 0.15 a + noise; reward -1 while ||e|| >= 0.1; success after 10 steps inside;
    failure (return -200) once |e| leaves the view [-1, 1]^2; horizon 200. State (e, gamma, a_prev)."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def _state(self):
        return np.concatenate([self.e, [0.9], self.prev_action]).astype(np.float32)

    def reset(self):
        self.e, self.prev_action = self.rng.uniform(-0.8, 0.8, 2), np.zeros(2)
        self.t = self.hold = 0
        self.ret = 0.0
        return self._state()

    def step(self, action):
        self.e = self.e - 0.15 * action + 0.01 * self.rng.standard_normal(2)
        self.prev_action, self.t = action, self.t + 1
        inside = np.linalg.norm(self.e) < 0.1
        self.hold = self.hold + 1 if inside else 0
        failed = np.abs(self.e).max() > 1.0
        reward = -200.0 - self.ret if failed else (0.0 if inside else -1.0)
        self.ret += reward
        success = self.hold >= 10
        return self._state(), reward, failed or success, self.t >= 200, success


def run_episode(env, policy, on_step=None):
    obs = env.reset()
    while True:
        action = policy(obs)
        next_obs, reward, terminated, truncated, success = env.step(action)
        if on_step:
            on_step(obs, action, reward, next_obs, terminated)
        obs = next_obs
        if terminated or truncated:
            return success, env.ret


def evaluate(agent, episodes=20):
    env = PointMassServo(seed=1000)
    return np.mean([run_episode(env, lambda o: agent.act(o, deterministic=True)) for _ in range(episodes)], axis=0)


@pytest.mark.slow
def test_bc_warm_started_sac_keeps_success_and_improves_return():
    """A sluggish expert (a = clip(e)) recorded with executed-action noise (DART-style): BC succeeds
    but slowly; a dozen episodes of SAC fine-tuning keep every success and shorten the episodes."""
    rng, env = np.random.default_rng(0), PointMassServo(seed=0)
    demos = ReplayBuffer(10_000, 5, 2, is_demo=True)
    for _ in range(50):
        run_episode(env, lambda o: np.clip(np.clip(o[:2], -1, 1) + 0.3 * rng.standard_normal(2), -1, 1),
                    lambda *t: demos.add_batch(*(np.asarray(x, np.float32)[None] for x in t)))
    agent = SACAgent(SACConfig(**SMALL, utd_ratio=2, bc_steps=1000, critic_pretrain_steps=1000))
    agent.pretrain_actor(demos)
    bc_success, bc_return = evaluate(agent)
    agent.pretrain_critic(demos)
    online = ReplayBuffer(10_000, 5, 2)
    sampler = MixedSampler(demos, online)

    def learn(*transition):
        online.add_batch(*(np.asarray(x, np.float32)[None] for x in transition))
        agent.update(sampler)

    for _ in range(12):
        run_episode(env, agent.act, learn)
    success, ret = evaluate(agent)
    assert bc_success == 1.0 and success == 1.0
    assert ret > bc_return + 3
