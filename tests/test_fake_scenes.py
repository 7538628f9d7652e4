"""The fake robot's evaluation scenes: a Scene request cuts the episode in progress (`reset`), starts the
sub-task's world with the seeds `pvp4real eval` uses, and its end comes back as a SceneEnd (real Zenoh)."""

from __future__ import annotations

import time

import numpy as np

import pvp4real.actor.drivers  # noqa: F401 - registers the fake driver
from pvp4real.actor.config import ActorConfig
from pvp4real.actor.driver import make_driver
from pvp4real.common import topics, transport
from pvp4real.common.protocol import Scene, SceneEnd, decode, encode
from pvp4real.common.sim import make_sim
from pvp4real.common.sim.evaluate import eval_seed
from tests.system_helpers import wait_for

MAX_TICKS = 2000


def test_a_scene_request_starts_the_subtask_world_and_its_end_is_answered(hub, sessions) -> None:
    net, robot = sessions(listen=[hub]), sessions(connect=[hub])
    ends: list[SceneEnd] = []
    sub = net.declare_subscriber(topics.sim_scene_end("r0"), lambda s: ends.append(decode(s.payload.to_bytes(),
                                                                                           SceneEnd)))
    driver = make_driver(ActorConfig(task="follow", robot="r0"), robot)
    driver.connect()
    pub = transport.declare_publisher(net, topics.sim_scene("r0"), transport.STATUS)
    try:
        assert transport.wait_matching(pub, 20)
        seed = eval_seed("follow", "sudden_stop", 3)
        pub.put(encode(Scene(robot="r0", t=time.monotonic(), request="q1", subtask="sudden_stop", trial=3,
                             world_seed=eval_seed("follow", "sudden_stop", 0), episode_seed=seed)))
        driver.read()
        wait_for(lambda: driver.episode_outcome() == "reset", 20, "the episode in progress to be cut")
        driver.start_episode()
        first = driver.read()
        expected = make_sim("follow", "coco", seed=eval_seed("follow", "sudden_stop", 0), scenario="sudden_stop")
        assert np.array_equal(first["box"], expected.reset(seed=seed)["box"])  # eval's world, eval's seed
        for _ in range(MAX_TICKS):  # nobody commands the base: the person walks off, the world ends it
            driver.read()
            if driver.episode_outcome() is not None:
                break
        outcome = driver.episode_outcome()
        driver.start_episode()
        back_to_training = driver.sim is driver.train_sim
        wait_for(lambda: ends, 20, "the SceneEnd")
    finally:
        driver.close()
        sub.undeclare()
    assert ends[0].request == "q1" and ends[0].subtask == "sudden_stop" and ends[0].outcome == outcome
    assert ends[0].steps > 0 and back_to_training
