"""The safe-navigation corridor: layout, hazards of each scenario, and the scene the camera renders.

The corridor runs along +x (20 m between its end walls, 2.5 m wide, y from 0 to 2.5), with door recesses in its
walls. Hazards sit in three zones centred at x = 5, 10 and 15 m (one every 5 m, as in the paper):
`box` (a static obstacle blocking the centre line), `crossing` (a person walks across when the robot comes),
`headon` (a person walks towards the robot along its lane: go round them), `estop` (a person hidden in a
doorway steps in front of the robot, stands 2 s, and steps back).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .camera import Look, Scene
from .walkers import Walker, Waypoint, random_colours

LENGTH_M, WIDTH_M = 20.0, 2.5
X_MIN, X_MAX = -0.5, 20.5  # end walls
START_X, GOAL_X = 0.5, 19.0
ZONES_X = (5.0, 10.0, 15.0)
ZONE_HALF_M = 2.5
RECESS_WIDTH_M, RECESS_DEPTH_M = 1.0, 0.7
MID_Y = WIDTH_M / 2
CRUISE_MPS = 0.9  # the expert's cruising speed; hazards are timed for it
ESTOP_WAIT_S = 2.0

NAV_SCENARIOS = ("train", "straight", "static", "dynamic", "estop")
# "building": the one corridor that training and evaluation share, as the paper's robot had one real corridor;
# "random": materials and lighting drawn per episode (a harder benchmark of appearance)
LOOKS = ("building", "random")
BUILDING_LOOK_SEED = 7
TRAIN_HAZARDS = ("none", "box", "crossing", "headon", "estop")
TRAIN_WEIGHTS = (0.15, 0.35, 0.17, 0.17, 0.16)

IN_CORRIDOR = (0.33, WIDTH_M - 0.33)  # where a person's centre may be when they step aside (radius 0.28)

MAT_WALL, MAT_DOOR, MAT_END, MAT_RECESS = 0, 1, 2, 3


@dataclasses.dataclass
class NavWorld:
    boxes: np.ndarray  # (B, 4)
    box_height: np.ndarray  # (B,)
    box_colour: np.ndarray  # (B, 3)
    bins: np.ndarray  # (N, 4) x, y, radius, height: round static obstacles
    bin_colour: np.ndarray  # (N, 3)
    walkers: list[Walker]
    recesses: list[tuple[float, int]]  # (x of the opening's start, side 0: y=0 wall / 1: y=W wall)
    hazards: list[tuple[int, str]]  # (zone index, kind) of every zone that holds a hazard
    start: tuple[float, float, float]
    look: Look
    walls: np.ndarray = dataclasses.field(init=False)
    wall_material: np.ndarray = dataclasses.field(init=False)

    def __post_init__(self) -> None:
        self.walls, self.wall_material = corridor_walls(self.recesses)

    def scene(self) -> Scene:
        """What the camera sees now (the people where they stand at this instant)."""
        people = np.array([[w.x, w.y, w.radius, w.height] for w in self.walkers]).reshape(-1, 4)
        people_albedo = np.array([w.colours for w in self.walkers], np.float32).reshape(-1, 3, 3)
        people_bands = np.array([[0.47 * w.height, 0.86 * w.height] for w in self.walkers]).reshape(-1, 2)
        box_albedo = np.repeat(self.box_colour[:, None, :], 3, axis=1)
        box_albedo[:, 2] *= 0.8  # a darker top rim: boxes read as boxes
        bin_albedo = np.repeat(self.bin_colour[:, None, :], 3, axis=1)
        bin_albedo[:, 0] *= 0.7
        box_bands = np.stack([np.zeros(len(self.boxes)), self.box_height - 0.08], axis=1)
        bin_bands = np.stack([np.full(len(self.bins), 0.12), self.bins[:, 3] - 0.1], axis=1)
        return Scene(
            walls=self.walls, wall_material=self.wall_material,
            boxes=self.boxes, box_height=self.box_height,
            cylinders=np.concatenate([self.bins, people]).astype(np.float64),
            albedo=np.concatenate([box_albedo, bin_albedo, people_albedo]).astype(np.float32),
            bands=np.concatenate([box_bands, bin_bands, people_bands]).astype(np.float32),
        )


def corridor_walls(recesses: list[tuple[float, int]]) -> tuple[np.ndarray, np.ndarray]:
    """Wall segments (and their materials) of the corridor with door recesses cut into its long walls."""
    segs: list[tuple[float, float, float, float]] = []
    mats: list[int] = []
    for side, y_wall, out in ((0, 0.0, -1.0), (1, WIDTH_M, 1.0)):
        x = X_MIN
        for x0 in sorted(r[0] for r in recesses if r[1] == side):
            x1, y_back = x0 + RECESS_WIDTH_M, y_wall + out * RECESS_DEPTH_M
            segs += [(x, y_wall, x0, y_wall), (x0, y_wall, x0, y_back), (x0, y_back, x1, y_back),
                     (x1, y_back, x1, y_wall)]
            mats += [MAT_WALL, MAT_RECESS, MAT_DOOR, MAT_RECESS]
            x = x1
        segs.append((x, y_wall, X_MAX, y_wall))
        mats.append(MAT_WALL)
    segs += [(X_MIN, 0.0, X_MIN, WIDTH_M), (X_MAX, 0.0, X_MAX, WIDTH_M)]
    mats += [MAT_END, MAT_END]
    return np.array(segs, np.float64), np.array(mats, np.int64)


# --------------------------------------------------------------------------------------------- scenarios
def zone_hazards(scenario: str, rng: np.random.Generator) -> list[str]:
    """The hazard of each of the three zones ('none' for an empty zone)."""
    if scenario == "straight":
        return ["none"] * 3
    if scenario == "static":
        return ["box"] * 3
    if scenario == "dynamic":
        first = str(rng.choice(["crossing", "headon"]))
        return [first, "headon" if first == "crossing" else "crossing", str(rng.choice(["crossing", "headon"]))]
    if scenario == "estop":
        hazards = ["none"] * 3
        hazards[int(rng.integers(0, 2))] = "estop"
        return hazards
    hazards = [str(h) for h in rng.choice(TRAIN_HAZARDS, size=3, p=TRAIN_WEIGHTS)]
    seen_estop = False
    for i, h in enumerate(hazards):  # one sudden appearance per corridor at most
        if h == "estop":
            hazards[i] = "box" if seen_estop else h
            seen_estop = True
    return hazards


def check_look(look: str) -> str:
    if look not in LOOKS:
        raise ValueError(f"nav look {look!r}: must be one of {LOOKS}")
    return look


def building_look() -> Look:
    """The fixed appearance of the default corridor (a fresh copy: callers may not share arrays)."""
    return Look.random(np.random.default_rng(BUILDING_LOOK_SEED), MID_Y)


def build_world(scenario: str, rng: np.random.Generator, look: str = "building") -> NavWorld:
    evaluating = scenario != "train"
    hazards = zone_hazards(scenario, rng)
    parts = _Parts()
    for zone, kind in enumerate(hazards):
        if kind != "none":
            _HAZARD_BUILDERS[kind](parts, zone, ZONES_X[zone], rng)
    parts.add_decor_doors(rng)
    if evaluating:
        start = (START_X, MID_Y + float(rng.uniform(-0.1, 0.1)), float(rng.uniform(-0.05, 0.05)))
    else:
        start = (START_X, float(rng.uniform(0.85, 1.65)), float(rng.uniform(-0.25, 0.25)))
    return NavWorld(
        boxes=np.array(parts.boxes, np.float64).reshape(-1, 4), box_height=np.array(parts.box_height, np.float64),
        box_colour=np.array(parts.box_colour, np.float32).reshape(-1, 3),
        bins=np.array(parts.bins, np.float64).reshape(-1, 4), bin_colour=np.array(parts.bin_colour).reshape(-1, 3),
        walkers=parts.walkers, recesses=parts.recesses,
        hazards=[(z, k) for z, k in enumerate(hazards) if k != "none"],
        start=start, look=Look.random(rng, MID_Y) if check_look(look) == "random" else building_look(),
    )


@dataclasses.dataclass
class _Parts:
    boxes: list = dataclasses.field(default_factory=list)
    box_height: list = dataclasses.field(default_factory=list)
    box_colour: list = dataclasses.field(default_factory=list)
    bins: list = dataclasses.field(default_factory=list)
    bin_colour: list = dataclasses.field(default_factory=list)
    walkers: list = dataclasses.field(default_factory=list)
    recesses: list = dataclasses.field(default_factory=list)

    def add_decor_doors(self, rng: np.random.Generator) -> None:
        """A few closed doorways for the walls to look like a building (never overlapping another)."""
        for _ in range(int(rng.integers(2, 5))):
            x0, side = float(rng.uniform(1.0, LENGTH_M - 2.0)), int(rng.integers(0, 2))
            if all(abs(x0 - x) > RECESS_WIDTH_M + 0.5 or s != side for x, s in self.recesses):
                self.recesses.append((x0, side))


def _obstacle(parts: _Parts, zone: int, x_zone: float, rng: np.random.Generator) -> None:
    """A box or a bin across the centre line, leaving one gap the robot fits through."""
    x_c = x_zone + float(rng.uniform(-0.4, 0.4))
    side = float(rng.choice([-1.0, 1.0]))
    colour = rng.uniform(0.1, 0.9, 3)
    if rng.random() < 0.75:
        depth, width = float(rng.uniform(0.4, 0.8)), float(rng.uniform(0.55, 0.85))
        y_c = MID_Y + side * float(rng.uniform(0.2, 0.4))
        parts.boxes.append((x_c - depth / 2, y_c - width / 2, x_c + depth / 2, y_c + width / 2))
        parts.box_height.append(float(rng.uniform(0.7, 1.3)))
        parts.box_colour.append(colour)
    else:
        radius = float(rng.uniform(0.3, 0.42))
        y_c = MID_Y + side * float(rng.uniform(0.15, 0.3))
        parts.bins.append((x_c, y_c, radius, float(rng.uniform(0.75, 1.15))))
        parts.bin_colour.append(colour)


def _crossing(parts: _Parts, zone: int, x_zone: float, rng: np.random.Generator) -> None:
    """A person by one wall walks across the robot's path when it comes near, into a doorway opposite."""
    x_c = x_zone + float(rng.uniform(-0.5, 0.5))
    from_right = rng.random() < 0.5
    y0, far_side = (0.35, 1) if from_right else (WIDTH_M - 0.35, 0)
    parts.recesses.append((x_c - RECESS_WIDTH_M / 2, far_side))
    speed = float(rng.uniform(0.8, 1.2))
    time_to_lane = abs(MID_Y - y0) / speed
    # timed so that a robot cruising on would meet the person in its lane
    trigger_dist = CRUISE_MPS * time_to_lane * float(rng.uniform(1.0, 1.5)) + 0.6
    path = [Waypoint(x_c, _inside_recess(far_side), speed)]
    parts.walkers.append(Walker("crossing", x_c, y0, path, trigger_x=x_c - trigger_dist,
                                height=float(rng.uniform(1.55, 1.9)), colours=random_colours(rng), zone=zone,
                                y_limits=IN_CORRIDOR))


def _headon(parts: _Parts, zone: int, x_zone: float, rng: np.random.Generator) -> None:
    """A person walks towards the robot in its lane, then turns off into a doorway."""
    # off the centre line (a robot driving on it still walks into them), leaving a wide gap on one side
    y = MID_Y + float(rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 0.45))
    x_s, x_e = x_zone + 2.0, x_zone - 2.0
    side = 0 if y < MID_Y else 1
    parts.recesses.append((x_e - 0.8, side))
    speed = float(rng.uniform(0.6, 1.0))
    path = [Waypoint(x_e, y, speed), Waypoint(x_e - 0.3, _inside_recess(side), 0.8)]
    parts.walkers.append(Walker("headon", x_s, y, path, trigger_x=x_s - float(rng.uniform(6.5, 8.0)),
                                height=float(rng.uniform(1.55, 1.9)), colours=random_colours(rng), zone=zone,
                                y_limits=IN_CORRIDOR))


def _inside_recess(side: int) -> float:
    """The y of a person standing inside a door recess of that wall (out of the corridor, out of view)."""
    return -0.42 if side == 0 else WIDTH_M + 0.42


def _estop(parts: _Parts, zone: int, x_zone: float, rng: np.random.Generator) -> None:
    """A person waits hidden in a doorway, steps in front of the robot, stands 2 s, and steps back."""
    x0 = x_zone + float(rng.uniform(-1.5, 1.0))
    side = int(rng.integers(0, 2))
    parts.recesses.append((x0, side))
    x_p = x0 + 0.3  # just behind the doorway's near jamb: out of sight of a robot coming down the corridor
    y_hide = -0.56 if side == 0 else WIDTH_M + 0.56
    speed = float(rng.uniform(1.3, 1.7))
    path = [Waypoint(x_p, MID_Y, speed, wait_s=ESTOP_WAIT_S), Waypoint(x_p, y_hide, speed)]
    parts.walkers.append(Walker("estop", x_p, y_hide, path, trigger_x=x_p - float(rng.uniform(2.5, 3.0)),
                                height=float(rng.uniform(1.55, 1.9)), colours=random_colours(rng),
                                lane_from_robot=True, zone=zone))


_HAZARD_BUILDERS = {"box": _obstacle, "crossing": _crossing, "headon": _headon, "estop": _estop}
