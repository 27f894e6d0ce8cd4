"""The default task's numbers pinned (images, states, rewards for fixed seeds), so that new variants
or refactors of tasks/ cannot change the regression baseline.

The figures were printed by the task at commit 0cb573e (before the realistic variant existed) on
this project's CPU renderer (Mesa lavapipe 25.0.7); the image hashes are exact, so a different
renderer build may legitimately change them - rerun the probe in this file's history then."""

import hashlib

import gymnasium as gym
import numpy as np
import pytest
import torch

from tasks import ENV_ID

PINNED = {
    0: dict(image_md5="328a85ec0ed7c7cbd80881f2a72d0009", goal_md5="f112616f9460646ce47e7f5a4f54f76d",
            image_sum=35812712, template_sum=486683, kinds=[3, 0, 2, 2, 3],
            true_error=[-0.27897727489471436, -0.0632772445678711],
            light=[4.020742416381836, 0.7484745383262634, 1.4446688890457153, 0.66529381275177],
            target_pose=[0.46073800325393677, 0.04734253138303757, 0.006068465765565634, 0.0671219527721405, 0.0,
                         0.0, 0.9977447986602783],
            step5_md5="11d436e3076331d8e7b0fb098675e311",
            step5_error=[-0.14929735660552979, -0.009777247905731201],
            step5_camera=[0.45908889174461365, 0.02200792357325554, 0.2999897301197052, -1.1265276953054126e-05,
                          -0.7071240544319153, 0.7070895433425903, 9.924172445607837e-06]),
    7: dict(image_md5="167543afe71a9f9fc70f2528f21ddee3", goal_md5="9e86a65ac58fd2244f6640ff00bfa143",
            image_sum=29976303, template_sum=476900, kinds=[0, 1, 0, 0, 3],
            true_error=[-0.37196123600006104, 0.5630048513412476],
            light=[5.715144634246826, 0.8157004714012146, 0.9521239399909973, 0.9518442153930664],
            target_pose=[0.356786847114563, 0.061583004891872406, 0.013236218132078648, 0.845621645450592, 0.0,
                         0.0, 0.5337827801704407],
            step5_md5="ebe46fe050eeebc788c8f21e155e4490",
            step5_error=[-0.24650460481643677, 0.4379088878631592],
            step5_camera=[0.42928290367126465, 0.020774953067302704, 0.30006060004234314, 1.5854833691264503e-05,
                          -0.7071236371994019, 0.7070899605751038, -3.623962038545869e-05]),
}


def md5(image: torch.Tensor) -> str:
    return hashlib.md5(image.numpy().tobytes()).hexdigest()


@pytest.fixture(scope="module")
def env():
    e = gym.make(ENV_ID)  # variant="default" is the default
    yield e
    e.close()


@pytest.mark.parametrize("seed", sorted(PINNED))
def test_default_task_reproduces_the_pinned_baseline(env, seed):
    pin = PINNED[seed]
    obs, _ = env.reset(seed=seed)
    extra = obs["extra"]
    image = obs["sensor_data"]["wrist"]["rgb"][0]
    assert env.unwrapped.variant == "default" and env.action_space.shape == (2,)
    assert int(image.long().sum()) == pin["image_sum"] and md5(image) == pin["image_md5"]
    assert md5(extra["goal_image"][0]) == pin["goal_md5"]
    assert int(extra["template"][0].long().sum()) == pin["template_sum"]
    assert extra["object_kinds"][0].tolist() == pin["kinds"]
    np.testing.assert_array_equal(extra["true_error"][0].numpy(), np.float32(pin["true_error"]))
    np.testing.assert_array_equal(extra["light_params"][0].numpy(), np.float32(pin["light"]))
    np.testing.assert_array_equal(extra["target_pose"][0].numpy(), np.float32(pin["target_pose"]))
    rewards = []
    for _ in range(5):
        obs, reward, *_ = env.step(torch.clamp(10 * obs["extra"]["true_error"], -1, 1))
        rewards.append(float(reward[0]))
    assert rewards == [-1.0] * 5
    assert md5(obs["sensor_data"]["wrist"]["rgb"][0]) == pin["step5_md5"]
    np.testing.assert_array_equal(obs["extra"]["true_error"][0].numpy(), np.float32(pin["step5_error"]))
    np.testing.assert_array_equal(obs["extra"]["camera_pose"][0].numpy(), np.float32(pin["step5_camera"]))
