"""SAC with a behaviour-cloning warm start on the servo state s(t) = (e_x, e_y, gamma, a(t-1)).

- ``sac``: ``SACConfig`` (every hyper-parameter) and ``SACAgent`` (networks, losses, updates,
  warm start, checkpoints, ``act``).
- ``buffer``: ``ReplayBuffer`` (fixed capacity) and ``MixedSampler`` (demo + online per batch).
- ``demos``: ``demo_buffer`` builds the demo buffer from a LeRobot v3 dataset.
- ``drq``: ``PixelSACAgent``, the end-to-end pixel baseline (DrQ-style conv encoder trained through
  the critic, random shift) on the wrist and goal images plus a(t-1), for the perception ablation.
- ``train``: the training loop of ``scripts/train_sac.py`` (``TrainConfig``, ``WarmStartConfig``), on
  ``pipeline.rollout.run_episodes`` like collection and evaluation.

Intended call sequence (BC warm start + SAC; the training script owns the environment)::

    from pipeline.rl.buffer import MixedSampler, ReplayBuffer
    from pipeline.rl.demos import demo_buffer      # imports lerobot (a few seconds)
    from pipeline.rl.sac import SACAgent, SACConfig

    agent = SACAgent(SACConfig(seed=0))
    demos = demo_buffer("datasets/default_demos")    # executed actions: consistent (s, a, s')
    agent.pretrain_actor(demo_buffer("datasets/default_demos", actions="recorded"))  # BC on clean labels
    agent.pretrain_critic(demos)                   # TD on demo transitions, BC actor frozen
    online = ReplayBuffer(100_000, obs_dim=5, action_dim=2)
    sampler = MixedSampler(demos, online, demo_fraction=0.5)
    obs = ...                                      # (N, 5) states of N envs
    for step in range(num_steps):
        action = agent.act(obs)                    # stochastic; act(obs, deterministic=True) to evaluate
        next_obs, reward, terminated, truncated, info = env.step(action)
        online.add_batch(obs, action, reward, next_obs, terminated)  # truncation still bootstraps
        agent.update(sampler)                      # utd_ratio critic updates + one actor/alpha update
        obs = next_obs                             # (reset the envs that terminated or truncated)
    agent.save("runs/x/agent.pt")                  # SACAgent.load(path) resumes bit-for-bit

``next_obs`` must be the real final state of an episode (before any reset). Demos recorded with
DART noise (``collect_demos.py --noise``) matter: with noise-free demos the pretrained critic's
action-gradient is spurious and the first online updates can wreck the actor (docs/design.md, "Agent";
``SACConfig.bc_weight`` - the warm start's TD3+BC term - and ``actor_warmup_updates`` soften it). SAC from scratch
samples ``online`` directly (``agent.update(online)``); BC only stops after ``pretrain_actor``.
For ``--resume``, save ``agent.state_dict()`` together with ``online.state_dict()``.
"""
