"""deploy/ exercised: deploy/fleet.py makes a fresh CA and device certificates once per session, a router from
deploy/zenoh/router.json5 runs as a Python session on a free loopback port (the configs' endpoints are replaced,
their TLS, user/password and access-control settings kept), and real client sessions try to get in."""

from __future__ import annotations

import json
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from pvp4real.common.config import NetConfig
from pvp4real.common.router import open_router
from pvp4real.common.transport import open_session, wait_matching
from tests.conftest import free_port

pytestmark = pytest.mark.slow  # starts processes (the fast tier refuses that)

ROOT = Path(__file__).resolve().parents[1]
FLEET = ROOT / "deploy" / "fleet.py"
NO_MESSAGE_S = 1.5  # how long a refused message is waited for


def make_fleet(out: Path, *robots: str) -> Path:
    """A fleet of these robot ids (an item starting with -- and its successor are passed as they are)."""
    args = [sys.executable, str(FLEET), "--out", str(out), "--in-place"]
    items = iter(robots)
    for robot in items:
        args += [robot, next(items)] if robot.startswith("--") else ["--robot", robot]
    run = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    return out


@pytest.fixture(scope="session")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_fleet(tmp_path_factory.mktemp("fleet"), "robot1", "robot2")


@pytest.fixture(scope="session")
def foreign_fleet(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Another fleet: same device names, another CA."""
    return make_fleet(tmp_path_factory.mktemp("foreign"), "robot1")


@pytest.fixture
def router(fleet: Path) -> Iterator[str]:
    """The fleet's router on a free port; yields the endpoint clients dial (the name in its certificate)."""
    port = free_port()
    with open_router(fleet / "router" / "zenoh.json5", [f"tls/127.0.0.1:{port}"]):
        yield f"tls/localhost:{port}"


@pytest.fixture
def connect(router: str) -> Iterator[Callable[[Path], zenoh.Session]]:
    opened: list[zenoh.Session] = []

    def open_(config: Path) -> zenoh.Session:
        session = open_session(NetConfig(mode="client", connect=[router], zenoh_config=str(config)))
        opened.append(session)
        return session

    yield open_
    for session in reversed(opened):
        session.close()


def variant(config: Path, tmp_path: Path, edit: Callable[[str], str]) -> Path:
    """A copy of a device's config with one thing changed."""
    out = tmp_path / f"{config.parent.name}-{len(list(tmp_path.iterdir()))}.json5"
    text = config.read_text()
    changed = edit(text)
    assert changed != text, "the edit changed nothing"
    out.write_text(changed)
    return out


def collect(session: zenoh.Session, key: str) -> queue.Queue:
    q: queue.Queue = queue.Queue()
    session.declare_subscriber(key, lambda s: q.put((str(s.key_expr), s.payload.to_bytes())))
    return q


def publish_matched(session: zenoh.Session, key: str, timeout: float = 5.0) -> zenoh.Publisher:
    pub = session.declare_publisher(key)
    assert wait_matching(pub, timeout), f"no subscriber of {key} reached this session"
    return pub


def nothing_arrives(q: queue.Queue) -> bool:
    try:
        got = q.get(timeout=NO_MESSAGE_S)
    except queue.Empty:
        return True
    raise AssertionError(f"a refused message arrived: {got}")


def test_router_admits_a_robot_with_its_credentials_and_the_streams_flow(fleet: Path, connect) -> None:
    learner, teleop = connect(fleet / "learner" / "zenoh.json5"), connect(fleet / "teleop" / "zenoh.json5")
    steps = collect(learner, "pvp4real/robot/*/step")  # the learner's wildcard subscription
    robot = connect(fleet / "robot1" / "zenoh.json5")
    takeovers = collect(robot, "pvp4real/robot/robot1/takeover")
    weights = collect(robot, "pvp4real/policy/default/weights")
    step_pub = publish_matched(robot, "pvp4real/robot/robot1/step")  # matches only thanks to the egress rule
    step_pub.put(b"step-1")
    assert steps.get(timeout=5.0) == ("pvp4real/robot/robot1/step", b"step-1")
    publish_matched(teleop, "pvp4real/robot/robot1/takeover").put(b"engage")
    assert takeovers.get(timeout=5.0)[1] == b"engage"
    publish_matched(learner, "pvp4real/policy/default/weights").put(b"weights-v1")
    assert weights.get(timeout=5.0)[1] == b"weights-v1"


def test_wrong_password_is_refused(fleet: Path, connect, tmp_path: Path) -> None:
    def wrong_password(text: str) -> str:
        return re.sub(r'password: "[^"]+"', 'password: "guess"', text)

    bad = variant(fleet / "robot1" / "zenoh.json5", tmp_path, wrong_password)
    with pytest.raises(zenoh.ZError):
        connect(bad)


@pytest.mark.parametrize("how", ["no certificate", "mtls off on the client"])
def test_missing_client_certificate_is_refused(fleet: Path, connect, tmp_path: Path, how: str) -> None:
    def drop_certificate(text: str) -> str:
        if how == "mtls off on the client":  # enable_mtls is needed on both sides
            return text.replace("enable_mtls: true", "enable_mtls: false")
        return re.sub(r"\s*connect_(private_key|certificate): \"[^\"]+\",", "", text)

    with pytest.raises(zenoh.ZError):
        connect(variant(fleet / "robot1" / "zenoh.json5", tmp_path, drop_certificate))


def test_certificate_of_another_ca_is_refused_even_with_the_right_password(
    fleet: Path, foreign_fleet: Path, connect, tmp_path: Path
) -> None:
    ours = fleet / "robot1" / "zenoh.json5"
    password = re.search(r'password: "([^"]+)"', ours.read_text()).group(1)
    foreign_cert = variant(ours, tmp_path, lambda t: t.replace(str(fleet / "robot1" / "key.pem"),
                                                               str(foreign_fleet / "robot1" / "key.pem"))
                           .replace(str(fleet / "robot1" / "cert.pem"), str(foreign_fleet / "robot1" / "cert.pem")))
    assert password in foreign_cert.read_text()
    with pytest.raises(zenoh.ZError):
        connect(foreign_cert)


def test_a_robot_cannot_publish_into_another_robots_subtree(fleet: Path, connect) -> None:
    learner = connect(fleet / "learner" / "zenoh.json5")
    robot2 = connect(fleet / "robot2" / "zenoh.json5")
    steps = collect(learner, "pvp4real/robot/*/step")
    takeovers = collect(robot2, "pvp4real/robot/robot2/takeover")
    robot1 = connect(fleet / "robot1" / "zenoh.json5")
    publish_matched(robot1, "pvp4real/robot/robot1/step").put(b"own step")
    assert steps.get(timeout=5.0) == ("pvp4real/robot/robot1/step", b"own step")  # robot1 is admitted and routed...
    robot1.put("pvp4real/robot/robot2/step", b"forged step")
    robot1.put("pvp4real/robot/robot2/takeover", b"forged takeover")
    assert nothing_arrives(steps) and nothing_arrives(takeovers)  # ...but its writes into robot2's subtree are dropped
    robot2.put("pvp4real/robot/robot2/step", b"genuine")  # positive control: the owner's own write arrives
    assert steps.get(timeout=5.0) == ("pvp4real/robot/robot2/step", b"genuine")


def test_a_robot_cannot_listen_to_another_robots_takeover(fleet: Path, connect) -> None:
    teleop = connect(fleet / "teleop" / "zenoh.json5")
    robot1, robot2 = connect(fleet / "robot1" / "zenoh.json5"), connect(fleet / "robot2" / "zenoh.json5")
    mine, eavesdrop = collect(robot1, "pvp4real/robot/robot1/takeover"), collect(robot2, "pvp4real/robot/robot1/**")
    publish_matched(teleop, "pvp4real/robot/robot1/takeover").put(b"engage robot1")
    assert mine.get(timeout=5.0)[1] == b"engage robot1"
    assert nothing_arrives(eavesdrop)


def test_without_the_egress_rule_the_learners_subscription_never_reaches_the_robot(
    fleet: Path, tmp_path: Path
) -> None:
    """A Zenoh fact, shown: drop robot1's 'listeners' rule from its policy and Steps never leave."""
    config = variant(fleet / "router" / "zenoh.json5", tmp_path, lambda t: t.replace(', "robot1-listeners"', ""))
    port = free_port()
    with open_router(config, [f"tls/127.0.0.1:{port}"]):
        net = {"mode": "client", "connect": [f"tls/localhost:{port}"]}
        with open_session(NetConfig(**net, zenoh_config=str(fleet / "learner" / "zenoh.json5"))) as learner, \
                open_session(NetConfig(**net, zenoh_config=str(fleet / "robot1" / "zenoh.json5"))) as robot:
            steps = collect(learner, "pvp4real/robot/*/step")
            pub = robot.declare_publisher("pvp4real/robot/robot1/step")
            assert not wait_matching(pub, NO_MESSAGE_S)
            pub.put(b"step")
            assert nothing_arrives(steps)


def test_router_command_runs_until_interrupted(fleet: Path) -> None:
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "pvp4real.common.cli", "router", "--config",
                             str(fleet / "router" / "zenoh.json5"), "--listen", f"tls/127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "listening on" in proc.stdout.readline()
        net = NetConfig(mode="client", connect=[f"tls/localhost:{port}"],
                        zenoh_config=str(fleet / "robot1" / "zenoh.json5"))
        with open_session(net) as robot:
            assert robot.info.routers_zid()  # admitted by the subprocess router
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_router_command_with_a_missing_file_says_so() -> None:
    run = subprocess.run([sys.executable, "-m", "pvp4real.common.cli", "router", "--config", "/nonexistent.json5"],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "no such config file" in run.stderr and "Traceback" not in run.stderr


def test_fleet_acl_names_every_robot_and_rejects_bad_ids(fleet: Path, tmp_path: Path) -> None:
    acl = json.loads(zenoh.Config.from_file(str(fleet / "router" / "zenoh.json5")).get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    published = {r["id"]: r["key_exprs"] for r in acl["rules"] if r["id"].endswith("-publish")}
    robot_streams = ("step", "status", "sim/state")
    assert published == {
        **{f"{r}-publish": [f"pvp4real/robot/{r}/{k}" for k in robot_streams] for r in ("robot1", "robot2")},
        "teleop-publish": ["pvp4real/robot/robot1/takeover", "pvp4real/robot/robot2/takeover"],
        "learner-publish": ["pvp4real/policy/*/weights", "pvp4real/policy/*/durable/**"]}
    assert all(r["permission"] == "allow" and len(r["flows"]) == 1 for r in acl["rules"])
    assert {s["id"] for s in acl["subjects"]} == {"learner", "teleop", "robot1", "robot2"}


@pytest.mark.parametrize("args,why", [
    (["--robot", "a/b"], "robot ids must be"), (["--robot", "learner"], "robot ids must be"), ([], "none given"),
    (["--robot", "a", "--robot", "a"], "given twice"), (["--robot", "localhost"], "router host name"),
    (["--robot", "127.0.0.1"], "robot ids must be"), (["--robot", "Laptop", "--router-host", "laptop"], "router host"),
    (["--robot", "a", "--teleop-robot", "b"], "not --robot ids"),
])
def test_fleet_rejects_ids_that_collide(args: list[str], why: str, tmp_path: Path) -> None:
    run = subprocess.run([sys.executable, str(FLEET), "--out", str(tmp_path / "x"), *args],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and why in run.stderr, run.stderr
    assert not (tmp_path / "x").exists()


def extended_key_usage(cert: Path) -> str:
    run = subprocess.run(["openssl", "x509", "-in", str(cert), "-noout", "-ext", "extendedKeyUsage"],
                         capture_output=True, text=True, timeout=30, check=True)
    return run.stdout.splitlines()[-1].strip()


def test_only_the_router_certificate_may_serve_tls(fleet: Path) -> None:
    server_and_client = "TLS Web Server Authentication, TLS Web Client Authentication"
    assert extended_key_usage(fleet / "router" / "cert.pem") == server_and_client
    for device in ("learner", "teleop", "robot1", "robot2"):
        assert extended_key_usage(fleet / device / "cert.pem") == "TLS Web Client Authentication", device


def test_every_file_is_private_from_its_creation(fleet: Path, tmp_path: Path) -> None:
    """Everything fleet.py writes is 0600 (folders 0700), also when it re-issues over wider files."""
    for path in [fleet, *fleet.rglob("*")]:
        assert path.stat().st_mode & 0o077 == 0, f"{path} is {oct(path.stat().st_mode)}"
    again = make_fleet(tmp_path / "again", "robot1")
    (again / "router" / "zenoh.json5").chmod(0o644)  # a wide file left from an older version of this script
    make_fleet(again, "robot1")
    assert (again / "router" / "zenoh.json5").stat().st_mode & 0o777 == 0o600
    source = FLEET.read_text()
    assert ".chmod(" not in source and "os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)" in source


def test_liveliness_and_the_weights_query_pass_the_acl(fleet: Path, connect) -> None:
    """What the actor does besides pub/sub: liveliness both ways and a query of the learner's newest weights."""
    from pvp4real.common.transport import LivelinessWatch, declare_token

    learner = connect(fleet / "learner" / "zenoh.json5")
    queryable = learner.declare_queryable("pvp4real/policy/default/weights", lambda q: q.reply(q.key_expr, b"newest"))
    learner_token = declare_token(learner, "pvp4real/policy/default/alive/learner")
    robots_alive = LivelinessWatch(learner, "pvp4real/robot/*/alive/*")
    robot = connect(fleet / "robot1" / "zenoh.json5")
    robot_token = declare_token(robot, "pvp4real/robot/robot1/alive/actor")
    learner_alive = LivelinessWatch(robot, "pvp4real/policy/default/alive/learner")
    try:
        assert robots_alive.wait(lambda keys: "pvp4real/robot/robot1/alive/actor" in keys, 5.0)
        assert learner_alive.wait(lambda keys: bool(keys), 5.0)
        replies = list(robot.get("pvp4real/policy/default/weights", timeout=5.0))
        assert [r.ok.payload.to_bytes() for r in replies if r.ok] == [b"newest"]
        forged = declare_token(robot, "pvp4real/robot/robot2/alive/actor")  # not its subtree: never seen
        assert not robots_alive.wait(lambda keys: "pvp4real/robot/robot2/alive/actor" in keys, NO_MESSAGE_S)
        forged.undeclare()
    finally:
        robots_alive.close()
        learner_alive.close()
        robot_token.undeclare()
        learner_token.undeclare()
        queryable.undeclare()


PROFILE_FOR_UNIT = {"/etc/pvp4real/robot.toml": ROOT / "deploy" / "robots" / "coco.toml",
                    "/etc/pvp4real/learner.toml": ROOT / "deploy" / "laptop" / "learner.toml",
                    "/etc/pvp4real/teleop.toml": ROOT / "deploy" / "laptop" / "teleop.toml"}


@pytest.mark.parametrize("name", ["fake", "coco", "go2"])
def test_robot_profiles_are_valid_actor_configs(name: str) -> None:
    from pvp4real.actor.config import ActorConfig
    from pvp4real.common.config import parse

    cfg = parse(ActorConfig, ["--config", str(ROOT / "deploy" / "robots" / f"{name}.toml")])
    assert cfg.driver == name if name != "coco" else cfg.driver == "ros2"
    if name != "fake":  # real robots join the fleet over TLS with their fleet.py config
        assert cfg.mode == "client" and cfg.connect[0].startswith("tls/") and cfg.zenoh_config.endswith("zenoh.json5")


def test_laptop_configs_are_valid() -> None:
    from pvp4real.common.config import parse
    from pvp4real.learner.config import LearnerConfig
    from pvp4real.teleop.config import TeleopConfig

    assert parse(LearnerConfig, ["--config", str(ROOT / "deploy" / "laptop" / "learner.toml")]).mode == "client"
    assert parse(TeleopConfig, ["--config", str(ROOT / "deploy" / "laptop" / "teleop.toml")]).device == "gamepad"


@pytest.mark.parametrize("unit", ["pvp4real-actor", "pvp4real-learner", "pvp4real-router", "pvp4real-teleop"])
def test_systemd_units_run_a_registered_command_with_valid_flags(unit: str, fleet: Path) -> None:
    from importlib.metadata import entry_points

    from pvp4real.actor.config import ActorConfig
    from pvp4real.common.config import parse
    from pvp4real.learner.config import LearnerConfig
    from pvp4real.teleop.config import TeleopConfig

    text = (ROOT / "deploy" / "systemd" / f"{unit}.service").read_text()
    argv = re.search(r"^ExecStart=(.+)$", text, re.M).group(1).split()
    assert argv[0].endswith("/bin/pvp4real") and argv[1] in {ep.name for ep in entry_points(group="pvp4real.commands")}
    env = dict(line.split("=", 1) for line in (fleet / "robot1" / "actor.env").read_text().splitlines())
    args = [env.get(a[2:-1], a) if a.startswith("${") else PROFILE_FOR_UNIT.get(a, a) for a in argv[2:]]
    if argv[1] == "actor":
        cfg = parse(ActorConfig, [str(a) for a in args])
        assert cfg.robot == "robot1" and cfg.connect == [env["PVP4REAL_CONNECT"]]
    elif argv[1] == "learner":
        parse(LearnerConfig, [str(a) for a in args])
    elif argv[1] == "teleop":
        parse(TeleopConfig, [str(a) for a in args])
    else:
        assert args == ["--config", "/etc/pvp4real/router/zenoh.json5"]  # where fleet.py's router/ is installed
    assert re.search(r"^UMask=0077$", text, re.M) and re.search(r"^NoNewPrivileges=yes$", text, re.M)


def test_router_learner_and_teleop_run_as_separate_users_that_cannot_see_each_others_secrets() -> None:
    users, hidden = {}, {}
    for part in ("router", "learner", "teleop"):
        text = (ROOT / "deploy" / "systemd" / f"pvp4real-{part}.service").read_text()
        users[part] = re.search(r"^User=(.+)$", text, re.M).group(1)
        hidden[part] = set(re.search(r"^InaccessiblePaths=(.+)$", text, re.M).group(1).split())
    assert len(set(users.values())) == 3 and "pvp4real" not in users.values()
    for part, paths in hidden.items():
        others = {f"/etc/pvp4real/{o}" for o in users if o != part}
        assert {p.lstrip("-") for p in paths} == others, part


def run_actor(fleet: Path, router: str, robot_id: str, config_of: str, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pvp4real.common.cli", "actor", "--driver", "fake", "--robot", robot_id,
         "--mode", "client", "--connect", router, "--zenoh-config", str(fleet / config_of / "zenoh.json5"),
         "--max-steps", "10", "--speedup", "5", "--unattended", *extra],  # no teleop here: the policy drives alone
        capture_output=True, text=True, timeout=120)


def keys_until(q: queue.Queue, enough: Callable[[list[str]], bool], timeout: float) -> list[str]:
    """Keys of the samples received, until `enough(keys)` or `timeout` seconds."""
    keys: list[str] = []
    deadline = time.monotonic() + timeout
    while not enough(keys) and time.monotonic() < deadline:
        try:
            keys.append(q.get(timeout=max(0.0, deadline - time.monotonic()))[0])
        except queue.Empty:
            break
    return keys


def test_the_actor_process_streams_through_the_fleet_router(fleet: Path, router: str, connect) -> None:
    """`pvp4real actor` with robot1's fleet config: its Steps reach the learner's wildcard subscription; the
    same process claiming to be robot2 (robot1's certificate and password) gets nothing through."""
    from pvp4real.common.transport import declare_token

    learner = connect(fleet / "learner" / "zenoh.json5")
    seen = collect(learner, "pvp4real/robot/*/step")
    status_sub = learner.declare_subscriber("pvp4real/robot/*/status", lambda s: seen.put((str(s.key_expr), b"")))
    token = declare_token(learner, "pvp4real/policy/default/alive/learner")  # what --wait-learner-s waits for
    # it starts once the learner's token shows and its Steps match (then waits out the 10 s for weights: none come)
    run = run_actor(fleet, router, "robot1", "robot1", "--wait-learner-s", "10")
    assert run.returncode == 0, run.stderr[-2000:]
    keys = keys_until(seen, lambda k: k.count("pvp4real/robot/robot1/step") >= 10, 5.0)
    assert keys.count("pvp4real/robot/robot1/step") == 10 and "pvp4real/robot/robot1/status" in keys
    keys_until(seen, lambda k: False, 0.5)  # whatever robot1 still had in flight
    run = run_actor(fleet, router, "robot2", "robot1")
    assert run.returncode == 0, run.stderr[-2000:]
    assert keys_until(seen, lambda k: bool(k), NO_MESSAGE_S) == []
    status_sub.undeclare()
    token.undeclare()


# ------------------------------------------------------------------ least privilege
def test_a_robot_cannot_write_its_own_takeover_nor_declare_a_teleop_token(fleet: Path, connect) -> None:
    from pvp4real.common.transport import LivelinessWatch, declare_token

    learner, teleop = connect(fleet / "learner" / "zenoh.json5"), connect(fleet / "teleop" / "zenoh.json5")
    takeovers = collect(learner, "pvp4real/robot/*/takeover")
    alive = LivelinessWatch(learner, "pvp4real/robot/*/alive/**")
    robot = connect(fleet / "robot1" / "zenoh.json5")
    teleops_of_robot = LivelinessWatch(robot, "pvp4real/robot/robot1/alive/teleop/*")
    tokens = [declare_token(robot, "pvp4real/robot/robot1/alive/actor")]
    try:
        assert alive.wait(lambda keys: "pvp4real/robot/robot1/alive/actor" in keys, 5.0)  # its own token: seen
        tokens += [declare_token(robot, k) for k in ("pvp4real/robot/robot1/alive/teleop/forged",
                                                     "pvp4real/robot/robot1/alive/teleop")]
        robot.put("pvp4real/robot/robot1/takeover", b"self-engage")
        assert nothing_arrives(takeovers)
        assert not alive.wait(lambda keys: any("teleop" in k for k in keys), NO_MESSAGE_S)
        tokens.append(declare_token(teleop, "pvp4real/robot/robot1/alive/teleop/pad-1"))  # the real teleop's
        assert teleops_of_robot.wait(lambda keys: "pvp4real/robot/robot1/alive/teleop/pad-1" in keys, 5.0)
        assert alive.wait(lambda keys: "pvp4real/robot/robot1/alive/teleop/pad-1" in keys, 5.0)
        assert not any("forged" in k or k.endswith("/teleop") for k in alive.alive())
        publish_matched(teleop, "pvp4real/robot/robot1/takeover").put(b"engage")
        assert takeovers.get(timeout=5.0) == ("pvp4real/robot/robot1/takeover", b"engage")  # the learner sees it
    finally:
        for token in tokens:
            token.undeclare()
        alive.close()
        teleops_of_robot.close()


def test_the_learner_cannot_publish_a_takeover(fleet: Path, connect) -> None:
    learner, teleop = connect(fleet / "learner" / "zenoh.json5"), connect(fleet / "teleop" / "zenoh.json5")
    robot = connect(fleet / "robot1" / "zenoh.json5")
    takeovers = collect(robot, "pvp4real/robot/robot1/takeover")
    publish_matched(teleop, "pvp4real/robot/robot1/takeover")  # the robot's subscription is routed
    learner.put("pvp4real/robot/robot1/takeover", b"learner engages")
    learner.put("pvp4real/robot/robot1/step", b"learner forges a step")
    assert nothing_arrives(takeovers)
    teleop.put("pvp4real/robot/robot1/takeover", b"engage")
    assert takeovers.get(timeout=5.0)[1] == b"engage"


def test_the_teleop_cannot_publish_weights_or_steps(fleet: Path, connect) -> None:
    learner, teleop = connect(fleet / "learner" / "zenoh.json5"), connect(fleet / "teleop" / "zenoh.json5")
    robot = connect(fleet / "robot1" / "zenoh.json5")
    weights, steps = collect(robot, "pvp4real/policy/default/weights"), collect(learner, "pvp4real/robot/*/step")
    publish_matched(learner, "pvp4real/policy/default/weights")
    publish_matched(robot, "pvp4real/robot/robot1/step")
    teleop.put("pvp4real/policy/default/weights", b"teleop weights")
    teleop.put("pvp4real/robot/robot1/step", b"teleop step")
    teleop.put("pvp4real/policy/default/durable/robot1", b"teleop watermark")
    assert nothing_arrives(weights) and nothing_arrives(steps)
    learner.put("pvp4real/policy/default/weights", b"v1")
    robot.put("pvp4real/robot/robot1/step", b"s1")
    assert weights.get(timeout=5.0)[1] == b"v1" and steps.get(timeout=5.0)[1] == b"s1"


def test_a_robot_cannot_publish_weights_nor_read_another_robots_watermark(fleet: Path, connect) -> None:
    learner = connect(fleet / "learner" / "zenoh.json5")
    robot1, robot2 = connect(fleet / "robot1" / "zenoh.json5"), connect(fleet / "robot2" / "zenoh.json5")
    weights = collect(robot2, "pvp4real/policy/default/weights")
    mine, theirs = (collect(robot1, "pvp4real/policy/default/durable/robot1"),
                    collect(robot2, "pvp4real/policy/default/durable/robot1"))
    queryable = learner.declare_queryable("pvp4real/policy/default/durable/*",
                                          lambda q: q.reply(q.key_expr, b"seq 41"))
    try:
        publish_matched(learner, "pvp4real/policy/default/weights")
        robot1.put("pvp4real/policy/default/weights", b"robot weights")
        robot1.put("pvp4real/policy/default/durable/robot2", b"robot watermark")
        assert nothing_arrives(weights)
        publish_matched(learner, "pvp4real/policy/default/durable/robot1").put(b"seq 40")
        assert mine.get(timeout=5.0)[1] == b"seq 40" and nothing_arrives(theirs)
        assert [r.ok.payload.to_bytes() for r in robot1.get("pvp4real/policy/default/durable/robot1", timeout=5.0)
                if r.ok] == [b"seq 41"]
        assert [r for r in robot2.get("pvp4real/policy/default/durable/robot1", timeout=NO_MESSAGE_S) if r.ok] == []
        router_admin = f"@/{robot1.info.routers_zid()[0]}/**"
        assert [r for r in robot1.get(router_admin, timeout=NO_MESSAGE_S) if r.ok] == []  # the admin space is closed
    finally:
        queryable.undeclare()


def test_the_teleop_drives_only_the_robots_it_is_given(tmp_path: Path) -> None:
    fleet = make_fleet(tmp_path / "fleet", "robot1", "robot2", "--teleop-robot", "robot1")
    port = free_port()
    with open_router(fleet / "router" / "zenoh.json5", [f"tls/127.0.0.1:{port}"]):
        net = {"mode": "client", "connect": [f"tls/localhost:{port}"]}
        with open_session(NetConfig(**net, zenoh_config=str(fleet / "teleop" / "zenoh.json5"))) as teleop, \
                open_session(NetConfig(**net, zenoh_config=str(fleet / "robot2" / "zenoh.json5"))) as robot2, \
                open_session(NetConfig(**net, zenoh_config=str(fleet / "robot1" / "zenoh.json5"))) as robot1:
            others = collect(robot2, "pvp4real/robot/robot2/takeover")
            own = collect(robot1, "pvp4real/robot/robot1/takeover")
            teleop.put("pvp4real/robot/robot2/takeover", b"engage robot2")
            assert nothing_arrives(others)
            publish_matched(teleop, "pvp4real/robot/robot1/takeover").put(b"engage robot1")
            assert own.get(timeout=5.0)[1] == b"engage robot1"


def test_revoke_removes_a_device_from_the_router(fleet: Path, tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "fleet"
    shutil.copytree(fleet, copy)
    run = subprocess.run([sys.executable, str(FLEET), "--out", str(copy), "--revoke", "robot2"],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and "revoked robot2" in run.stdout, run.stderr
    router_text = (copy / "router" / "zenoh.json5").read_text()
    assert "robot2" not in router_text and "robot2" not in (copy / "router" / "credentials.txt").read_text()
    assert not (copy / "robot2").exists() and (copy / "router" / "zenoh.json5").stat().st_mode & 0o777 == 0o600
    port = free_port()
    with open_router(copy / "router" / "zenoh.json5", [f"tls/127.0.0.1:{port}"]):
        net = {"mode": "client", "connect": [f"tls/localhost:{port}"]}
        with pytest.raises(zenoh.ZError):  # robot2's certificate is still CA-signed, but its login is gone
            open_session(NetConfig(**net, zenoh_config=str(fleet / "robot2" / "zenoh.json5")))
        with open_session(NetConfig(**net, zenoh_config=str(copy / "robot1" / "zenoh.json5"))) as robot1:
            assert robot1.info.routers_zid()
    again = subprocess.run([sys.executable, str(FLEET), "--out", str(copy), "--revoke", "robot2"],
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 1 and "not a device of this fleet" in again.stderr


# ------------------------------------------------------------------ human labels only from the human
def forged_step(i: int) -> bytes:
    import numpy as np

    from pvp4real.common.protocol import Step, encode

    return encode(Step(robot="robot1", t=float(i), seq=i + 1, episode="forged", index=i,
                       a_n=np.zeros(2, np.float32), a_h=np.array([1.0, 1.0], np.float32), intervened=True,
                       takeover_start=i == 0, teleop="pad", takeover_seq=i,
                       box=np.array([0.5, 0.5, 0.2, 0.4, 1.0], np.float32)))


def forged_takeover(i: int) -> bytes:
    import numpy as np

    from pvp4real.common.protocol import Takeover, encode

    return encode(Takeover(robot="robot1", t=float(i), seq=i, engaged=True, a_h=np.array([1.0, 1.0], np.float32),
                           teleop="pad"))


@pytest.mark.timeout(300)
def test_forged_human_labels_add_no_row_to_d_h_while_the_real_teleops_land(
    fleet: Path, router: str, connect, tmp_path: Path
) -> None:
    """robot1, with its own valid credentials, claims 40 interventions (and tries to back them with Takeovers on
    its own key): 0 rows reach D_h. robot2, driven by the real `pvp4real teleop` through the same router, does."""
    from pvp4real.learner.config import LearnerConfig
    from pvp4real.learner.service import LearnerService
    from tests.system_helpers import in_thread, interrupt, read_json, start, wait_for

    run_dir = tmp_path / "run"
    lcfg = LearnerConfig(task="follow", mode="client", connect=[router], batch_size=32, run_dir=str(run_dir),
                         device="cpu", zenoh_config=str(fleet / "learner" / "zenoh.json5"))
    service = LearnerService(lcfg, connect(fleet / "learner" / "zenoh.json5"), run_dir)
    stop = threading.Event()
    learner = in_thread(service.run, stop)
    try:
        robot1 = connect(fleet / "robot1" / "zenoh.json5")
        steps = publish_matched(robot1, "pvp4real/robot/robot1/step")
        for i in range(40):
            robot1.put("pvp4real/robot/robot1/takeover", forged_takeover(i))  # refused by the router's ACL
            steps.put(forged_step(i))
        # all 39 transitions of the 40 Steps are stored as novice ones: 0 rows in D_h
        wait_for(lambda: service.model.replay_buffer.novice.size() == 39, 60, "the forged Steps' transitions")
        assert service.model.replay_buffer.human.size() == 0 and service.ingest.stats.steps == 40
        assert service.labels.report()["forged"] == {"robot1": 40} and service.labels.report()["takeovers"] == 0

        net = ["--mode", "client", "--connect", router]
        teleop = start(["teleop", "--device", "simulated", "--robot", "robot2", *net,
                        "--zenoh-config", str(fleet / "teleop" / "zenoh.json5")], tmp_path / "teleop.log")
        stats = tmp_path / "actor.json"
        actor = start(["actor", "--driver", "fake", "--robot", "robot2", *net, "--zenoh-config",
                       str(fleet / "robot2" / "zenoh.json5"), "--max-steps", "200", "--speedup", "4",
                       "--wait-learner-s", "30", "--stats-file", str(stats)], tmp_path / "actor.log")
        try:
            assert actor.wait(240) == 0, (tmp_path / "actor.log").read_text()[-2000:]
        finally:
            interrupt(actor)
            interrupt(teleop)
        sent = read_json(stats)["steps"]
        wait_for(lambda: service.ingest.stats.steps >= 40 + sent, 60, "robot2's Steps")
        verified = service.labels.report()["verified"]
        human = service.model.replay_buffer.human.size()
        assert verified.get("robot2", 0) >= 1 and 1 <= human <= verified["robot2"]  # the person's labels land
        assert "robot1" not in verified and service.labels.report()["forged"]["robot1"] == 40
    finally:
        stop.set()
        learner.join(60)
        service.close()
