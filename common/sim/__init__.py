"""The fake robot: a 2D simulator of the paper's two tasks, their scenarios, experts and the simulated human.

`make_sim(task, embodiment, seed, scenario)` gives a `Sim` (contracts.md); importing this package registers the
Gymnasium envs `Pvp4Real/Nav-v0` and `Pvp4Real/Follow-v0`.
"""

from .base import FAILURES, REASONS, BaseSim
from .envs import ENV_IDS, FollowEnv, NavEnv, Pvp4RealEnv, make_sim, register_envs
from .follow import FollowSim
from .human import DEFAULT_EPSILON, DEFAULT_SIGMA, SimulatedHuman, Watch, gaussian_density
from .nav import NavSim
from .nav_world import NAV_SCENARIOS
from .person import FOLLOW_SCENARIOS
from .profiles import CONTROL_DT, CONTROL_HZ, PROFILES, Profile, get_profile

Sim = BaseSim
SCENARIOS = {"nav": NAV_SCENARIOS, "follow": FOLLOW_SCENARIOS}

register_envs()

__all__ = [
    "CONTROL_DT", "CONTROL_HZ", "DEFAULT_EPSILON", "DEFAULT_SIGMA", "ENV_IDS", "FAILURES", "FOLLOW_SCENARIOS",
    "NAV_SCENARIOS", "PROFILES", "REASONS", "SCENARIOS", "BaseSim", "FollowEnv", "FollowSim", "NavEnv", "NavSim",
    "Profile", "Pvp4RealEnv", "Sim", "SimulatedHuman", "Watch", "gaussian_density", "get_profile", "make_sim",
    "register_envs",
]
