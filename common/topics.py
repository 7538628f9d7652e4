"""Every Zenoh key expression of the system, built in one place (docs/how-it-works.md, "What travels").

Publishers use the concrete keys; only subscribers use the wildcards (`*` for "any robot").
"""

from __future__ import annotations

ROOT = "pvp4real"
ANY = "*"
ROLES = ("actor", "teleop", "learner")


def _check_id(kind: str, value: str) -> str:
    if not value or any(c in value for c in "/*$?#@ "):
        raise ValueError(f"{kind} id {value!r}: must be non-empty, without '/', '*', '$', '?', '#', '@' or spaces")
    return value


def robot(robot_id: str) -> str:
    """The subtree of one robot: pvp4real/robot/<id> (`*` for every robot)."""
    return f"{ROOT}/robot/{robot_id if robot_id == ANY else _check_id('robot', robot_id)}"


def step(robot_id: str) -> str:
    return f"{robot(robot_id)}/step"


def lost(robot_id: str) -> str:
    """The actor's lost notices: `Message(robot, t, seq)` for a sent Step whose spool record was damaged."""
    return f"{robot(robot_id)}/lost"


def takeover(robot_id: str) -> str:
    return f"{robot(robot_id)}/takeover"


def status(robot_id: str) -> str:
    return f"{robot(robot_id)}/status"


def sim_state(robot_id: str) -> str:
    return f"{robot(robot_id)}/sim/state"


def sim_scene(robot_id: str) -> str:
    """An evaluation session's Scene requests to a fake robot."""
    return f"{robot(robot_id)}/sim/scene"


def sim_scene_end(robot_id: str) -> str:
    """The fake robot's SceneEnd answers: how each requested scene's episode ended."""
    return f"{robot(robot_id)}/sim/scene_end"


def robot_alive(robot_id: str, role: str) -> str:
    """Liveliness token of a process serving one robot (role: actor or teleop)."""
    if role not in ROLES and role != ANY:
        raise ValueError(f"role {role!r}: must be one of {ROLES}")
    return f"{robot(robot_id)}/alive/{role}"


def teleop_alive(robot_id: str, teleop_id: str) -> str:
    """Liveliness token of one teleop process serving a robot (`*` for any teleop of it)."""
    tid = teleop_id if teleop_id == ANY else _check_id("teleop", teleop_id)
    return f"{robot(robot_id)}/alive/teleop/{tid}"


def policy(name: str) -> str:
    return f"{ROOT}/policy/{name if name == ANY else _check_id('policy', name)}"


def weights(name: str) -> str:
    return f"{policy(name)}/weights"


def learner_alive(name: str) -> str:
    """Liveliness token of the learner training policy `name`."""
    return f"{policy(name)}/alive/learner"


def durable(name: str, robot_id: str) -> str:
    """The learner's durable watermark for one robot: the highest Step seq recorded with all before it."""
    rid = robot_id if robot_id == ANY else _check_id("robot", robot_id)
    return f"{policy(name)}/durable/{rid}"


def trained(name: str, robot_id: str) -> str:
    """A paced learner's Trained mark for one robot: the highest Step seq whose transitions are all trained."""
    rid = robot_id if robot_id == ANY else _check_id("robot", robot_id)
    return f"{policy(name)}/trained/{rid}"


def robot_of(key: str) -> str | None:
    """The robot id in a concrete key under pvp4real/robot/<id>/..., else None."""
    parts = str(key).split("/")
    if len(parts) >= 3 and parts[0] == ROOT and parts[1] == "robot":
        return parts[2]
    return None
