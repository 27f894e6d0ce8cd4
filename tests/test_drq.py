"""The end-to-end pixel agent (pipeline/rl/drq.py), its observation (pipeline/pixel_state.py), and a
tiny pixel training run that checkpoints and resumes."""

import csv

import pytest
import torch

from pipeline.pixel_state import downsample
from pipeline.rl.buffer import ReplayBuffer
from pipeline.rl.drq import PIXEL_CHANNELS, PixelConfig, PixelEncoder, PixelSACAgent, _EncodedSampler, random_shift
from pipeline.rl.sac import SACConfig

SMALL = dict(hidden_dim=32, batch_size=16, utd_ratio=1, actor_warmup_updates=0)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def pixel_buffer(n: int, size: int, seed: int = 0) -> ReplayBuffer:
    g = torch.Generator().manual_seed(seed)
    shape = (PIXEL_CHANNELS, size, size)
    buffer = ReplayBuffer(n, 2, 2, image_shape=shape)
    buffer.add_batch(torch.rand(n, 2, generator=g), torch.rand(n, 2, generator=g) * 2 - 1, -torch.ones(n),
                     torch.rand(n, 2, generator=g), torch.zeros(n),
                     pixels=torch.randint(0, 256, (n, *shape), generator=g, dtype=torch.uint8),
                     next_pixels=torch.randint(0, 256, (n, *shape), generator=g, dtype=torch.uint8))
    return buffer


def agent_for(size: int = 64, seed: int = 0) -> PixelSACAgent:
    pixels = PixelConfig(image_size=size)
    return PixelSACAgent(SACConfig(obs_dim=pixels.feature_dim + 2, seed=seed, **SMALL), pixels)


@pytest.mark.parametrize("size", [64, 84])
def test_encoder_maps_both_image_sizes_to_layer_normed_squashed_features(size):
    """(B, 6, S, S) in [0, 255], uint8 or float alike, -> tanh of a LayerNorm: per image, atanh of the
    features has mean 0 and a standard deviation of at most 1 (LayerNorm's eps takes a little off). Fails
    without the norm (mean off 0), or with the tanh before it (atanh of values past 1); the old bound
    |tanh| <= 1 could not fail."""
    torch.manual_seed(0)
    encoder = PixelEncoder(PixelConfig(image_size=size))
    pixels = torch.randint(0, 256, (3, PIXEL_CHANNELS, size, size), dtype=torch.uint8)
    with torch.no_grad():
        features = encoder(pixels)
        torch.testing.assert_close(encoder(pixels.float()), features, rtol=0, atol=0)
    assert features.shape == (3, 50) and not torch.allclose(features[0], features[1])
    normed = torch.atanh(features.double())
    torch.testing.assert_close(normed.mean(1), torch.zeros(3, dtype=torch.double), rtol=0, atol=1e-3)
    std = normed.std(1, unbiased=False)
    assert torch.all((0.5 < std) & (std <= 1 + 1e-4)), std


def test_random_shift_moves_wrist_and_goal_together_within_the_pad():
    g = torch.Generator().manual_seed(0)
    wrist = torch.randint(0, 256, (32, 3, 20, 20), generator=g, dtype=torch.uint8)
    shifted = random_shift(torch.cat([wrist, wrist], 1), pad=3, generator=g)
    assert shifted.shape == (32, 6, 20, 20) and shifted.dtype == torch.float32
    assert torch.equal(shifted[:, :3], shifted[:, 3:])  # one offset per sample for all channels
    padded = torch.nn.functional.pad(wrist.float(), (3,) * 4, mode="replicate")
    offsets = set()
    for b in range(32):  # each output is the padded image cropped at one offset in [0, 6]^2
        found = [(dy, dx) for dy in range(7) for dx in range(7)
                 if torch.equal(padded[b, :, dy:dy + 20, dx:dx + 20], shifted[b, :3])]
        assert found, f"sample {b} is not a crop of its padded image"
        offsets.add(found[0])
    assert len(offsets) > 5, "the offsets should vary across the batch"
    assert torch.equal(random_shift(wrist, pad=0, generator=g), wrist.float())


def test_downsample_is_the_box_mean():
    images = torch.randint(0, 256, (2, 256, 256, 3), dtype=torch.uint8)
    small = downsample(images, 64)
    expected = images.float().reshape(2, 64, 4, 64, 4, 3).mean((2, 4)).permute(0, 3, 1, 2).round()
    assert small.dtype == torch.uint8 and small.shape == (2, 3, 64, 64) and torch.equal(small.float(), expected)
    assert downsample(images, 84).shape == (2, 3, 84, 84)


def test_buffer_stores_images_as_uint8_and_refuses_other_images():
    buffer = pixel_buffer(8, 16)
    assert buffer.pixels.dtype == torch.uint8
    batch = buffer.sample(4, torch.Generator().manual_seed(0))
    assert batch.pixels.shape == (4, PIXEL_CHANNELS, 16, 16) and batch.next_pixels.dtype == torch.uint8
    restored = ReplayBuffer.from_state_dict(buffer.state_dict())
    assert torch.equal(restored.pixels, buffer.pixels) and restored.image_shape == (PIXEL_CHANNELS, 16, 16)
    row = dict(obs=torch.zeros(1, 2), action=torch.zeros(1, 2), reward=torch.zeros(1), next_obs=torch.zeros(1, 2),
               terminated=torch.zeros(1))
    with pytest.raises(ValueError, match="uint8 of shape"):
        buffer.add_batch(**row, pixels=torch.zeros(1, PIXEL_CHANNELS, 16, 16), next_pixels=torch.zeros(1, 6, 16, 16))
    with pytest.raises(ValueError, match="pass pixels and next_pixels exactly when"):
        buffer.add_batch(**row)
    with pytest.raises(ValueError, match="pass pixels and next_pixels exactly when"):
        ReplayBuffer(4, 2, 2).add_batch(**row, pixels=torch.zeros(1, 6, 16, 16, dtype=torch.uint8),
                                        next_pixels=torch.zeros(1, 6, 16, 16, dtype=torch.uint8))


def test_critic_gradient_reaches_the_encoder_and_the_actor_gradient_does_not():
    agent = agent_for(64)
    batch = _EncodedSampler(pixel_buffer(64, 64), agent).sample(16, agent.generator)
    assert batch.obs.shape == (16, 52) and batch.obs.requires_grad and not batch.next_obs.requires_grad

    agent.critic_loss(batch).backward(retain_graph=True)
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.encoder.parameters())

    for module in (agent.encoder, agent.actor):
        module.zero_grad(set_to_none=True)
    agent.actor_loss(batch)[0].backward()
    assert all(p.grad is None for p in agent.encoder.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.actor.parameters())

    before = [p.clone() for p in agent.encoder.parameters()]
    agent.update(pixel_buffer(64, 64))  # the critic optimiser steps the encoder
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.encoder.parameters()))


def test_pixel_agent_checkpoint_round_trip_and_refusals(tmp_path):
    buffer = pixel_buffer(64, 64)
    agent = agent_for(64, seed=2)
    for _ in range(2):
        agent.update(buffer)
    agent.save(tmp_path / "agent.pt")
    loaded = PixelSACAgent.load(tmp_path / "agent.pt")
    obs = {"pixels": buffer.pixels[:4], "state": buffer.obs[:4]}
    assert torch.equal(agent.act_on(obs, deterministic=True), loaded.act_on(obs, deterministic=True))
    assert agent.update(buffer) == loaded.update(buffer)  # same optimiser (encoder included) and RNG state
    with pytest.raises(ValueError, match="give it a ReplayBuffer made with image_shape"):
        agent.update(ReplayBuffer.from_arrays(torch.zeros(4, 2), torch.zeros(4, 2), torch.zeros(4),
                                              torch.zeros(4, 2), torch.zeros(4)))
    with pytest.raises(ValueError, match="read the matcher errors"):
        PixelSACAgent(SACConfig(obs_dim=52, mount_rotation_augment=True), PixelConfig())
    with pytest.raises(NotImplementedError, match="no warm start"):
        agent.pretrain_critic(buffer)


def test_pixel_env_gives_wrist_and_goal_images_and_the_previous_action():
    from pipeline.servo_env import make_servo_env

    with pytest.raises(ValueError, match="reward_source must be 'true'"):
        make_servo_env(observation="pixels", reward_source="matcher")
    env = make_servo_env(observation="pixels", image_size=64)
    try:
        obs, _ = env.reset(seed=3)
        assert obs["pixels"].shape == (1, 6, 64, 64) and obs["pixels"].dtype == torch.uint8
        assert torch.equal(obs["pixels"][:, 3:], downsample(obs["extra"]["goal_image"], 64))
        assert torch.equal(obs["pixels"][:, :3], downsample(obs["sensor_data"]["wrist"]["rgb"], 64))
        assert torch.equal(obs["state"], torch.zeros(1, 2)) and env.single_state_space.shape == (2,)
        obs, *_ = env.step(torch.tensor([[0.5, 2.0]]))
        assert torch.allclose(obs["state"], torch.tensor([[0.5, 1.0]]))  # clipped as the task clips it
        assert not torch.equal(obs["pixels"][:, :3], obs["pixels"][:, 3:])
    finally:
        env.close()


def test_tiny_pixel_run_checkpoints_and_resumes(tmp_path):
    from pipeline.rl.train import CHECKPOINT, TrainConfig, load_checkpoint, train

    def tiny(episodes: int) -> TrainConfig:
        return TrainConfig(out=tmp_path / "run", agent="pixels", demos=None, online_episodes=episodes, eval_every=1,
                           eval_episodes=1, final_eval_episodes=1, max_episode_steps=8, learning_starts=4,
                           sac=SACConfig(**SMALL))

    first = train(tiny(1))
    assert first["online_episodes"] == 1 and "eval_success_rate" in first
    state = load_checkpoint(tmp_path / "run" / CHECKPOINT)
    assert state["online"]["pixels"].dtype == torch.uint8 and state["online"]["pixels"].shape[1:] == (6, 64, 64)
    assert "encoder" in state["agent"]
    resumed = train(tiny(2))
    assert resumed["online_episodes"] == 2 and resumed["env_steps"] == 16
    with open(tmp_path / "run" / "train_episodes.csv") as f:
        episodes = list(csv.DictReader(f))
    assert [int(r["episode"]) for r in episodes] == [1, 2] and int(episodes[1]["updates"]) > 0
    agent = PixelSACAgent.load(tmp_path / "run" / "agent.pt")
    assert agent.counters["updates"] == 16 - 4 + 1
    with pytest.raises(ValueError, match="no warm start"):
        train(TrainConfig(out=tmp_path / "warm", agent="pixels", bc_warmstart=True))


def test_pixel_observation_through_worker_processes():
    """``num_envs > 1`` on the CPU: each worker runs the one-scene pixel env; same pixels as alone."""
    from pipeline.servo_env import make_servo_env

    vec, single = make_servo_env(observation="pixels", num_envs=2), make_servo_env(observation="pixels")
    try:
        obs, _ = vec.reset(seed=[5, 6])
        assert obs["pixels"].shape == (2, 6, 64, 64) and obs["pixels"].dtype == torch.uint8
        assert vec.single_state_space.shape == (2,)
        alone, _ = single.reset(seed=6)
        assert torch.equal(obs["pixels"][1:], alone["pixels"])
    finally:
        vec.close()
        single.close()


def test_ablation_summaries_first_80pct_and_the_interval_over_seeds_and_episodes():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts" / "bench"))
    from ablate_perception import bootstrap_ci, first_at_least

    assert first_at_least([0, 10, 20, 30], [0.1, 0.75, 0.8, 0.95]) == 20
    assert first_at_least([0, 10], [0.1, 0.79]) is None
    assert bootstrap_ci([1.0, 1.0], [50, 50]) == [1.0, 1.0]
    lo, hi = bootstrap_ci([0.5], [20])  # one seed: the episodes' binomial spread
    assert 0.2 <= lo < 0.5 < hi <= 0.8
    lo_seeds, hi_seeds = bootstrap_ci([0.2, 0.8], [1000, 1000])  # seeds disagree: the interval spans them
    assert lo_seeds < 0.3 and hi_seeds > 0.7


def test_ablation_only_seeds_runs_those_seeds_and_leaves_the_report_to_the_full_command(tmp_path, monkeypatch):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts" / "bench"))
    import ablate_perception

    calls = []
    monkeypatch.setattr(ablate_perception, "run", lambda cfg: calls.append((cfg.agent, cfg.seed, cfg.out.name)))
    assert ablate_perception.main(["--seeds", "3", "--only-seeds", "2", "--out", str(tmp_path)]) == {}
    assert calls == [("state", 2, "state_seed2"), ("pixels", 2, "pixels_seed2")]
    assert not (tmp_path / "ablation.json").exists() and not (tmp_path / "ablation_config.json").exists()
    with pytest.raises(SystemExit, match="0 .. 2"):
        ablate_perception.main(["--seeds", "3", "--only-seeds", "3", "--out", str(tmp_path)])
