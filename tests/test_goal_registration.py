"""The 3-axis state's scale error from registering the wrist image on the goal image."""

import cv2
import numpy as np
import pytest
import torch

from pipeline.perception.goal_registration import GoalRegistration


def textured_goal(seed: int = 0) -> np.ndarray:
    """A 256 px RGB picture with structure at several scales (smoothed noise)."""
    rng = np.random.default_rng(seed)
    layers = [cv2.resize(rng.uniform(0, 255, (n, n, 3)).astype(np.float32), (256, 256), interpolation=cv2.INTER_CUBIC)
              for n in (8, 32, 96)]
    return np.clip(sum(layers) / 3, 0, 255).astype(np.uint8)


def zoomed(goal: np.ndarray, sigma: float, goal_centre, centre) -> np.ndarray:
    """The view in which goal point q appears at centre + sigma (q - goal_centre)."""
    to_goal = np.array([[1 / sigma, 0, goal_centre[0] - centre[0] / sigma],
                        [0, 1 / sigma, goal_centre[1] - centre[1] / sigma]], np.float32)
    return cv2.warpAffine(goal, to_goal, (256, 256), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("sigma", [0.72, 0.9, 1.0, 1.035, 1.2, 1.4])
def test_recovers_a_known_scale_about_the_matched_centres(sigma):
    registration = GoalRegistration()
    goal = textured_goal()
    goal_centre, centre = (127.5, 130.0), (140.2, 115.7)
    view = zoomed(goal, sigma, goal_centre, centre)
    log_sigma, score = registration.log_scale(torch.from_numpy(view[None]), registration.prepare(torch.from_numpy(goal[None])),
                                              torch.tensor([centre]), torch.tensor([goal_centre]))
    assert abs(float(log_sigma[0]) - np.log(sigma)) < 0.01
    assert float(score[0]) > 0.8


def test_no_estimate_near_the_border_for_a_lost_match_or_a_wrong_place():
    registration = GoalRegistration()
    goal = textured_goal()
    goals = registration.prepare(torch.from_numpy(np.stack([goal] * 3)))
    views = torch.from_numpy(np.stack([zoomed(goal, 1.1, (128, 128), (128, 128)), textured_goal(1), goal]))
    centres = torch.tensor([[8.0, 128.0], [128.0, 128.0], [float("nan"), 128.0]])
    log_sigma, _ = registration.log_scale(views, goals, centres, torch.full((3, 2), 128.0))
    assert torch.isnan(log_sigma).all()  # border; another picture (score below min_score); lost match


def test_realistic_scale_error_follows_the_camera_height():
    """At the goal xy, rendered from 2 cm below to 2 cm above the goal height under the servo
    phase's lighting and clutter: e_s = log(0.30 / h) to 0.015 (0.5 cm) on most scenes, and always
    of the right sign 1 cm away from the goal."""
    import gymnasium as gym

    import tasks
    from pipeline.perception import make_matcher
    from tasks.ur5e import HOME_CAMERA_HEIGHT, camera_height_qpos
    from tasks.visual_servo import Pose

    env = gym.make(tasks.ENV_ID, variant="realistic", obs_mode="rgb")
    task, index = env.unwrapped, torch.arange(1)
    matcher, registration = make_matcher("hncc_mobilenet_v2"), GoalRegistration()
    heights = HOME_CAMERA_HEIGHT + np.array([-0.02, -0.01, 0.0, 0.01, 0.02])
    errors = []
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        # move the scene (objects, table, clutter) so that the target is under the home camera
        xy = torch.stack([o.pose.p[:, :2] for o in task.objects], 1)
        shift = torch.as_tensor(task._home_ground_xy(), dtype=torch.float32) - xy[:, 0]
        task._place_objects(index, xy + shift[:, None], torch.stack([o.pose.q for o in task.objects], 1))
        task._place_table(index, shift)
        for item in task.clutter:
            p = item.pose.p.clone()
            p[:, :2] += shift
            item.set_pose(Pose.create_from_pq(p, item.pose.q))
        goal = obs["extra"]["goal_image"]
        prepared = matcher.prepare(obs["extra"]["template"])
        goal_centre = matcher.match_batch(goal, prepared)[:, :2]
        for h in heights:
            task._set_robot(camera_height_qpos(float(h))[None])
            view = task._render_wrist_rgb()
            centre = matcher.match_batch(view, prepared)[:, :2]
            log_sigma, _ = registration.log_scale(view, registration.prepare(goal), centre, goal_centre)
            errors.append((float(log_sigma[0]), float(np.log(HOME_CAMERA_HEIGHT / h))))
    env.close()
    measured, true = np.array(errors).T
    assert np.mean(np.abs(measured - true) < 0.015) >= 0.8
    one_cm = np.abs(true) > 0.02
    assert np.all(np.sign(measured[one_cm]) == np.sign(true[one_cm]))
