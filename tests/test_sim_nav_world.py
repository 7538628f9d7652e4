"""The corridor as a camera can learn it: one building's look, people who walk round a robot in their way, an
expert that reads only what the frames show and recovers from any state it is handed, and a simulated human who
takes over a stalled or colliding robot."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from pvp4real.common.sim import SimulatedHuman, Watch, make_sim
from pvp4real.common.sim.envs import Pvp4RealEnv
from pvp4real.common.sim.human import HOLD_STEPS, NOT_SEEN, TTC_S
from pvp4real.common.sim.nav_world import IN_CORRIDOR, MID_Y, building_look
from pvp4real.common.sim.walkers import Walker, Waypoint
from tests.test_sim_nav import QUIET, world


def test_the_building_look_is_the_same_corridor_in_every_episode() -> None:
    looks = [make_sim("nav", seed=s).world.look for s in range(3)]
    for look in looks[1:]:
        assert np.array_equal(look.wall_albedo, looks[0].wall_albedo)
        assert look.light_rgb.tolist() == looks[0].light_rgb.tolist()
    assert np.array_equal(building_look().floor_albedo, looks[0].floor_albedo)
    other = make_sim("nav", seed=1, look="random").world
    assert not np.array_equal(other.look.wall_albedo, looks[0].wall_albedo)
    assert np.array_equal(other.boxes, make_sim("nav", seed=1).world.boxes)  # the look never moves the layout
    with pytest.raises(ValueError, match="look"):
        make_sim("nav", look="castle")


def _standing_robot_meets(person: Walker, steps: int = 29):
    """The robot stands still (29 steps: 'stuck' would end the episode at 30) while the person comes."""
    sim = make_sim("nav", **QUIET)
    sim.load_world(world(walkers=[person], start=(6.0, MID_Y, 0.0)))
    gaps = []
    for _ in range(steps):
        sim.step(np.zeros(2))
        gaps.append(sim.contact_distance())
    return sim, min(gaps)


def test_a_headon_walker_steps_round_a_robot_that_stands_in_their_lane() -> None:
    person = Walker("headon", 7.5, MID_Y + 0.1, [Waypoint(2.0, MID_Y + 0.1, 0.9)], trigger_x=0.0,
                    y_limits=IN_CORRIDOR)
    sim, closest = _standing_robot_meets(person)
    assert sim.outcome is None and closest > 0.0
    assert person.x < sim.robot.x - 1.0  # got past: no standoff
    assert IN_CORRIDOR[0] <= person.y <= IN_CORRIDOR[1]


def test_a_crossing_walker_walks_round_a_robot_in_its_way() -> None:
    person = Walker("crossing", 6.3, 0.35, [Waypoint(6.3, 2.9, 1.0)], trigger_x=0.0, y_limits=IN_CORRIDOR)
    sim, closest = _standing_robot_meets(person)
    assert sim.outcome is None and closest > 0.0
    assert person.y > 2.5  # reached the doorway across the corridor


def test_the_expert_reads_motion_not_the_kind_of_a_person() -> None:
    actions = {}
    for kind in ("headon", "estop"):
        person = Walker(kind, 9.0, MID_Y - 0.3, [Waypoint(3.0, MID_Y - 0.3, 0.8)], trigger_x=2.0)
        sim = make_sim("nav", **QUIET)
        sim.camera = False
        sim.load_world(world(walkers=[person], start=(1.0, MID_Y, 0.0)))
        actions[kind] = []
        while not sim.done:
            actions[kind].append(sim.expert_action())
            sim.step(actions[kind][-1])
        assert sim.outcome == "success"
    assert np.array_equal(np.array(actions["headon"]), np.array(actions["estop"]))


def _handed(scenario: str, seed: int, policy, steps: int):
    sim = make_sim("nav", scenario=scenario)
    sim.camera = False  # nobody here reads the frames (test_no_camera_moves_nothing_differently)
    sim.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        if sim.done:
            return None
        sim.step(policy(sim, rng))
    p, v = sim.profile, abs(sim.robot.v)
    stopping_m = v * p.latency_s + v * v / (2 * p.acc_max) + 0.05
    return sim if sim.contact_distance() > stopping_m else None  # past saving is not a state to hand over


HANDERS = {
    "random": lambda sim, rng: rng.uniform(-1.0, 1.0, 2),
    "straight": lambda sim, rng: np.array([0.6, 0.0]),
    "creep": lambda sim, rng: np.array([0.15, 0.0]),
}


def test_no_camera_moves_nothing_differently() -> None:
    """A sim without its camera (no frames rendered) drives the same episode as one with it."""
    runs = []
    for camera in (True, False):
        sim = make_sim("nav", scenario="dynamic")
        sim.camera = camera
        sim.reset(seed=101)
        rng = np.random.default_rng(0)
        poses = []
        for step in range(60):
            if sim.done:
                break
            sim.step(sim.expert_action() if step % 3 else rng.uniform(-1.0, 1.0, 2))
            poses.append((*sim.robot.pose(), *(w.x for w in sim.world.walkers), sim.outcome))
        runs.append(poses)
        assert (sim.frame != {}) == camera
    assert runs[0] == runs[1] and len(runs[0]) > 20


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["static", "dynamic", "estop"])
def test_the_expert_drives_on_from_states_where_other_policies_left_the_robot(scenario: str) -> None:
    """Nose to a box, facing a wall, stopped before a person: every state the robot can still stop in is solvable."""
    handed = 0
    for seed in range(3):
        for name, policy in HANDERS.items():
            for steps in (20, 45, 70):
                sim = _handed(scenario, 100 + seed, policy, steps)
                if sim is None:
                    continue
                handed += 1
                sim._x_history[:-1] = [sim.robot.x - 1.0] * (len(sim._x_history) - 1)  # "stuck" counts from here
                while not sim.done:
                    sim.step(sim.expert_action())
                assert sim.outcome == "success", (name, seed, steps)
    assert handed >= 10


def test_a_person_takes_over_a_stalled_robot_and_holds_a_second() -> None:
    human = SimulatedHuman()
    expert, still = np.array([0.6, 0.0]), np.zeros(2)
    assert human.reason(still, expert) is None  # the paper's rule alone lets a robot stand
    assert human.reason(still, expert, Watch(moved_m=0.02)) == "stalled"
    assert human.reason(still, np.array([0.1, 0.0]), Watch(moved_m=0.02)) is None  # the expert waits too
    assert human.reason(np.array([0.5, 0.0]), expert, Watch(moved_m=0.02)) is None  # it is setting off
    assert human.reason(expert, expert, Watch(ttc_s=TTC_S - 0.1)) == "collision"
    engaged = [human.step(still, expert, Watch(moved_m=0.02))[0]]
    engaged += [human.step(expert, expert, Watch())[0] for _ in range(HOLD_STEPS + 2)]
    assert engaged == [True] * HOLD_STEPS + [False] * 3
    assert human.reasons == {"stalled": 1, "holding": HOLD_STEPS - 1}


def test_the_robot_reports_what_a_watching_person_sees() -> None:
    sim = make_sim("nav", **QUIET)
    sim.load_world(world(boxes=[(2.0, 0.8, 2.4, 1.7)], start=(1.0, MID_Y, 0.0)))
    assert sim.watch(np.zeros(2)).moved_m == NOT_SEEN  # not a second of history yet
    for _ in range(8):
        sim.step(np.zeros(2))
    cues = sim.watch(np.array([1.0, 0.0]))
    assert cues.moved_m < 0.01
    assert 0.3 < cues.ttc_s < 1.5  # 0.7 m to the box at full throttle from rest
    assert sim.watch(np.zeros(2)).ttc_s == NOT_SEEN
    turned = copy.deepcopy(sim)
    assert turned.watch(np.array([0.0, 1.0])).ttc_s == NOT_SEEN  # turning on the spot touches nothing


@pytest.mark.slow
@pytest.mark.parametrize("task", ["nav", "follow"])
def test_doing_nothing_costs_the_person_many_takeovers_and_the_expert_none(task: str) -> None:
    rates = {}
    for name in ("expert", "zero"):
        env = Pvp4RealEnv(task)
        env.reset(seed=0)
        flags = []
        for _ in range(300):
            action = env.sim.expert_action() if name == "expert" else np.zeros(2, np.float32)
            _, _, term, trunc, info = env.step(action)
            flags.append(info["takeover"])
            if term or trunc:
                env.reset()
        rates[name] = float(np.mean(flags))
    assert rates["expert"] == 0.0
    assert rates["zero"] > 0.3
