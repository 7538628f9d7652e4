"""Human following: the pinhole projection, the detector, lost / too close / too far, the sub-tasks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pvp4real.common.sim import make_sim
from pvp4real.common.sim.follow import LOST_STEPS, project_person
from pvp4real.common.sim.person import Person, Segment
from pvp4real.common.sim.profiles import get_profile

EXACT = {"v_noise": 0.0, "w_noise": 0.0, "wobble_w": 0.0, "detector_noise": 0.0, "detector_noise_px": 0.0,
         "dropout": 0.0, "camera_jitter_deg": 0.0}


def standing(x: float, y: float, seconds: float = 60.0, height: float = 1.8) -> Person:
    return Person(x, y, 0.0, [Segment("stand", duration_s=seconds)], height=height, half_width=0.25)


def test_box_of_a_person_at_a_known_pose_is_the_pinhole_projection() -> None:
    cam = get_profile("coco").follow_camera
    box, visible = project_person(cam, (0.0, 0.0, 0.0), 5.0, 0.5, 1.8, 0.25, pitch_deg=0.0)
    # by hand: the camera sits 0.2 m ahead of the robot's centre, 0.6 m up, looking along +x
    depth, h = 5.0 - 0.2, 0.6
    fx = 640 / math.tan(math.radians(69.4 / 2))
    fy = 360 / math.tan(math.radians(42.5 / 2))
    expected = [640 - fx * 0.75 / depth, 360 - fy * (1.8 - h) / depth, 640 - fx * 0.25 / depth, 360 + fy * h / depth]
    assert box == pytest.approx(expected, abs=1e-6)
    assert visible == 1.0


def test_projection_with_pitch_and_heading() -> None:
    cam = get_profile("go2").follow_camera  # pitched up 8°
    theta = math.radians(30)
    # the person straight ahead along the robot's heading, 3 m beyond the camera
    cx, cy = 0.2 * math.cos(theta) + 3.0 * math.cos(theta), 0.2 * math.sin(theta) + 3.0 * math.sin(theta)
    box, _ = project_person(cam, (0.0, 0.0, theta), cx, cy, 1.7, 0.25)
    p = math.radians(cam.pitch_deg)
    up_feet, up_head = -cam.mount_height_m, 1.7 - cam.mount_height_m
    v = [cam.cy - cam.fy * (-3.0 * math.sin(p) + z * math.cos(p)) / (3.0 * math.cos(p) + z * math.sin(p))
         for z in (up_head, up_feet)]
    u_left = cam.cx - cam.fx * 0.25 / (3.0 * math.cos(p) + up_feet * math.sin(p))
    assert box[1] == pytest.approx(v[0]) and box[3] == pytest.approx(v[1])
    assert box[0] == pytest.approx(u_left)
    assert project_person(cam, (0.0, 0.0, math.pi), cx, cy, 1.7, 0.25) is None  # behind the camera


def test_noiseless_frame_is_the_normalised_clipped_projection() -> None:
    sim = make_sim("follow", seed=0, **EXACT)
    frame = sim.load_person(standing(3.0, 0.3))
    cam = sim.profile.follow_camera
    u0, v0, u1, v1 = np.clip(project_person(cam, (0, 0, 0), 3.0, 0.3, 1.8, 0.25)[0], 0, [1280, 720, 1280, 720])
    expected = [(u0 + u1) / 2 / 1280, (v0 + v1) / 2 / 720, (u1 - u0) / 1280, (v1 - v0) / 720, 1.0]
    assert frame["box"] == pytest.approx(expected, abs=1e-6)
    assert frame["box"][0] < 0.5  # left of the robot's axis → left half of the image


def test_turning_away_loses_the_person_after_the_tracker_gives_up() -> None:
    sim = make_sim("follow", seed=0, **EXACT)
    sim.load_person(standing(3.0, 0.0))
    first_unseen = None
    while not sim.done:
        sim.step(np.array([0.0, 1.0]))
        if first_unseen is None and sim.frame["box"][4] == 0.0:
            first_unseen = sim.steps
    assert sim.outcome == "lost"
    assert sim.steps == first_unseen + LOST_STEPS - 1


def test_too_close_and_too_far() -> None:
    sim = make_sim("follow", seed=0, **EXACT)
    sim.load_person(standing(3.0, 0.0))
    while not sim.done:
        sim.step(np.array([1.0, 0.0]))
    assert sim.outcome == "too_close" and 0.7 < sim.distance < 1.0
    sim.load_person(Person(3.0, 0.0, 0.0, [Segment("walk", 30.0, 1.3)]))
    while not sim.done:
        sim.step(np.array([0.0, 0.0]))
    assert sim.outcome == "too_far" and sim.distance > 5.0


def test_dropouts_blank_the_box_but_do_not_lose_the_person() -> None:
    sim = make_sim("follow", seed=0, **{**EXACT, "dropout": 1.0})
    sim.load_person(standing(3.0, 0.0, seconds=3.0))
    frames = [sim.step(np.zeros(2))["box"] for _ in range(15) if not sim.done]
    assert all((f == 0).all() for f in frames)
    assert sim.outcome == "success"  # the person stood their 3 s, the robot kept them in view


def test_detector_noise_and_dropouts_are_there_by_default() -> None:
    sim = make_sim("follow", "go2", seed=0)
    sim.load_person(standing(3.0, 0.0))
    boxes = np.array([sim.step(np.zeros(2))["box"] for _ in range(100)])
    valid = boxes[:, 4] == 1.0
    assert 0.6 < valid.mean() < 1.0
    assert boxes[valid, 0].std() > 0.001


@pytest.mark.parametrize("embodiment", ["coco", "go2"])
@pytest.mark.parametrize("scenario", ["straight", "left_curve", "right_curve", "sharp_turn", "sudden_stop", "train"])
def test_expert_follows_every_behaviour(embodiment: str, scenario: str) -> None:
    sim = make_sim("follow", embodiment, seed=0, scenario=scenario)
    for seed in range(2):
        sim.reset(seed=seed)
        while not sim.done:
            sim.step(sim.expert_action())
        assert sim.outcome == "success"


def test_sharp_turn_loses_a_robot_that_drives_straight() -> None:
    sim = make_sim("follow", seed=0, scenario="sharp_turn")
    while not sim.done:
        sim.step(np.array([0.6, 0.0]))
    assert sim.outcome == "lost"
