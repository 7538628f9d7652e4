"""The navigation corridor: collisions, stuck, the e-stop person, the camera, and its sub-tasks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pvp4real.common.obs import DEPTH_MAX_M
from pvp4real.common.sim import make_sim
from pvp4real.common.sim.camera import Look
from pvp4real.common.sim.nav import STUCK_WINDOW_STEPS
from pvp4real.common.sim.nav_world import ESTOP_WAIT_S, MID_Y, WIDTH_M, X_MAX, NavWorld
from pvp4real.common.sim.walkers import Walker

QUIET = {"v_noise": 0.0, "w_noise": 0.0, "wobble_w": 0.0}


def world(boxes=(), walkers=(), start=(0.5, MID_Y, 0.0), seed: int = 0) -> NavWorld:
    """A hand-built corridor: no doors, these boxes and people, a random look."""
    boxes = np.array(boxes, np.float64).reshape(-1, 4)
    return NavWorld(boxes=boxes, box_height=np.full(len(boxes), 1.0), box_colour=np.full((len(boxes), 3), 0.5),
                    bins=np.zeros((0, 4)), bin_colour=np.zeros((0, 3)), walkers=list(walkers), recesses=[],
                    hazards=[], start=start, look=Look.random(np.random.default_rng(seed)))


def run(sim, action, steps: int = 400) -> None:
    for _ in range(steps):
        if sim.done:
            return
        sim.step(np.asarray(action, np.float64))


def test_driving_into_a_box_is_a_collision_and_stops_at_contact() -> None:
    sim = make_sim("nav", seed=0, **QUIET)
    sim.load_world(world(boxes=[(3.0, 0.9, 3.5, 1.6)]))
    run(sim, [1.0, 0.0])
    assert sim.outcome == "collision"
    # stopped where the substep before contact left it: touching distance, never inside the box
    assert 0.0 <= sim.contact_distance() < 0.04
    assert sim.robot.x + 0.3 == pytest.approx(3.0, abs=0.04)
    assert sim.robot.v == 0.0


def test_turning_into_the_wall_is_a_collision() -> None:
    sim = make_sim("nav", seed=0, **QUIET)
    sim.load_world(world())
    run(sim, [0.5, 1.0])
    assert sim.outcome == "collision"
    assert sim.robot.y > WIDTH_M - 0.3 - 0.05 or sim.robot.y < 0.35 or sim.robot.x < 0.0


def test_walking_into_a_person_is_a_collision() -> None:
    person = Walker("headon", 4.0, MID_Y, [], trigger_x=math.inf)
    sim = make_sim("nav", seed=0, **QUIET)
    sim.load_world(world(walkers=[person]))
    run(sim, [0.6, 0.0])
    assert sim.outcome == "collision"
    assert math.hypot(sim.robot.x - 4.0, sim.robot.y - MID_Y) == pytest.approx(0.3 + person.radius, abs=0.03)


def test_standing_still_or_spinning_is_stuck_after_the_window() -> None:
    for action in ([0.0, 0.0], [0.0, 1.0]):
        sim = make_sim("nav", seed=0, **QUIET)
        sim.camera = False  # no frames needed (test_sim_nav_world: the same episode without them)
        sim.load_world(world())
        run(sim, action)
        assert (sim.outcome, sim.steps) == ("stuck", STUCK_WINDOW_STEPS)


def test_slow_progress_is_not_stuck_and_reaching_the_end_is_success() -> None:
    sim = make_sim("nav", seed=0, **QUIET)
    sim.camera = False
    sim.load_world(world())
    run(sim, [0.6, 0.0])
    assert sim.outcome == "success" and sim.score == 1.0


def test_camera_sees_a_wall_at_its_true_depth_and_the_floor_below() -> None:
    sim = make_sim("nav", seed=0, **QUIET)
    w = world(start=(X_MAX - 3.0, MID_Y, 0.0))
    w.look.depth_noise = w.look.depth_dropout = 0.0
    frame = sim.load_world(w)
    cam = sim.profile.nav_camera
    wall_depth = 3.0 - cam.forward_offset_m
    assert frame["depth"][40:44, 40:44] == pytest.approx(wall_depth, abs=1e-4)  # the end wall, straight ahead
    bottom = (cam.cy - 83.5) / cam.fy  # the bottom row looks down at the floor
    assert frame["depth"][83, 42] == pytest.approx(cam.mount_height_m / -bottom, abs=1e-4)
    assert frame["rgb"].dtype == np.uint8 and frame["rgb"].std() > 5.0
    assert frame["depth"].min() >= 0.0 and frame["depth"].max() <= DEPTH_MAX_M


def test_a_box_ahead_appears_in_the_middle_of_the_frame_and_nearer_than_the_wall() -> None:
    sim = make_sim("nav", seed=0, **QUIET)
    sim.load_world(world(boxes=[(3.0, 1.0, 3.5, 1.5)]))
    assert (sim.renderer.last_surface[:, 38:46] == 0).any()  # object 0 = the box
    assert (sim.renderer.last_surface[:, :5] == -1).all()  # the sides see walls
    near = sim.frame["depth"][42, 42]
    assert near == pytest.approx(3.0 - 0.5 - sim.profile.nav_camera.forward_offset_m, abs=0.1)


@pytest.mark.slow
def test_random_looks_vary_lighting_and_colours_between_episodes() -> None:
    means = [make_sim("nav", seed=s, look="random").frame["rgb"].reshape(-1, 3).mean(axis=0) for s in range(4)]
    assert np.ptp(np.array(means), axis=0).max() > 15.0


@pytest.mark.slow
def test_estop_person_appears_in_front_and_leaves_after_two_seconds() -> None:
    sim = make_sim("nav", seed=0, scenario="estop")
    sim.reset(seed=3)
    person = next(p for p in sim.world.walkers if p.kind == "estop")
    k = len(sim.world.boxes) + len(sim.world.bins) + sim.world.walkers.index(person)  # its object index
    seen_before, in_front, robot_v_there = [], [], []
    while not sim.done:
        sim.step(sim.expert_action())
        visible = bool((sim.renderer.last_surface == k).any())
        if person.triggered_at is None:
            seen_before.append(visible or 0.0 <= person.y <= WIDTH_M)
        ahead = person.x - sim.robot.x
        if abs(person.y - sim.robot.y) < 0.35 and 0.5 < ahead < 3.5:
            in_front.append(sim.t)
            robot_v_there.append(sim.robot.v)
            assert visible
    assert not any(seen_before)  # hidden in a doorway, out of the corridor, until it steps out
    stood, back = person.path
    walk_out = abs(stood.y - back.y) / stood.speed  # from the doorway (where it walks back to) to the lane
    assert person.arrived_at[0] - person.triggered_at == pytest.approx(walk_out, abs=0.03)
    assert person.departed_at[0] - person.arrived_at[0] == pytest.approx(ESTOP_WAIT_S, abs=0.021)
    assert in_front and max(in_front) - min(in_front) >= ESTOP_WAIT_S - 0.2  # stood in front of the robot 2 s
    assert person.y < 0.0 or person.y > WIDTH_M  # and went back out of the corridor
    assert min(robot_v_there) < 0.05 and sim.outcome == "success"  # the expert stopped, then went on


@pytest.mark.parametrize("scenario", ["straight", "static", "dynamic", "estop"])
def test_expert_passes_and_straight_policy_fails_obstacles(scenario: str) -> None:
    expert = make_sim("nav", seed=0, scenario=scenario)
    expert.camera = False
    expert.reset(seed=100)
    while not expert.done:
        expert.step(expert.expert_action())
    assert expert.outcome == "success" and expert.score == 1.0
    if scenario != "straight":
        blind = make_sim("nav", seed=0, scenario=scenario)
        blind.camera = False
        blind.reset(seed=100)
        run(blind, [0.6, 0.0])
        assert blind.outcome == "collision" and blind.score < 1.0
