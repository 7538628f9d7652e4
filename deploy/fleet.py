#!/usr/bin/env python3
"""Makes a fleet's keys and Zenoh configs: a CA, a certificate + key + password per device, the router's
credentials and access-control list, and each device's zenoh.json5 from the templates in deploy/zenoh/.

    python deploy/fleet.py --out fleet --router-host laptop.local --robot coco1 --robot go2-1

writes fleet/ca.pem + fleet/ca-key.pem (keep the key on the laptop, offline if you can) and one folder per
device: fleet/router, fleet/learner, fleet/teleop, fleet/<robot id>. Copy router/, learner/ and teleop/ into
the laptop's --install-dir (default /etc/pvp4real, giving /etc/pvp4real/router/...), and the files of each
robot's folder into that robot's --install-dir itself (/etc/pvp4real/zenoh.json5, ...): the configs name their
files there. `--in-place` writes the generated folders' own paths instead (tests, or everything on one machine).
Needs only Python 3 and the `openssl` command. Re-running with the same --out keeps the CA (and so every
device already issued) and issues the listed devices again.

    python deploy/fleet.py --out fleet --revoke coco1

removes a device from router/credentials.txt and the router's ACL and deletes its folder (reinstall router/ and
restart the router). Every file is written private (0600, folders 0700) from its creation. Robot ids must be
unique and differ from the router's host names; only the router's certificate may serve TLS (serverAuth).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import shutil
import subprocess
import sys
from pathlib import Path

TEMPLATES = Path(__file__).resolve().parent / "zenoh"
LAPTOP_DEVICES = ("router", "learner", "teleop")
ID_PATTERN = re.compile(r"^[A-Za-z0-9_-]+$")  # a robot id is one key chunk (common/topics.py)
ALWAYS_ROUTER_HOSTS = ("localhost", "127.0.0.1")  # in the router's certificate whatever --router-host says
STATE = "fleet.json"  # what was issued (ids, hosts, port; no secret): what --revoke rebuilds the router from
ROBOT = "pvp4real/robot"
POLICY = "pvp4real/policy"


class FleetError(RuntimeError):
    pass


def write_private(path: Path, text: str) -> None:
    """Writes `text` readable by its owner only from the first byte: a fresh 0600 file renamed over the old one
    (so an older file's wider mode never lingers, and no chmod is ever needed after the fact)."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def openssl(*args: str, cwd: Path) -> None:
    run = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True)
    if run.returncode != 0:
        raise FleetError(f"openssl {args[0]} failed: {run.stderr.strip()}")


def make_ca(out: Path, days: int) -> None:
    """A self-signed EC P-256 CA (kept if it already exists, so earlier devices stay valid)."""
    if (out / "ca.pem").is_file() and (out / "ca-key.pem").is_file():
        return
    openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
            "-keyout", "ca-key.pem", "-out", "ca.pem", "-days", str(days), "-subj", "/CN=pvp4real fleet CA",
            "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
            cwd=out)


def issue(out: Path, name: str, sans: list[str], days: int) -> Path:
    """<out>/<name>/{key.pem, cert.pem, ca.pem}: CN = name (the router's ACL subject). Only the router's
    certificate may serve TLS (serverAuth): a device's certificate cannot pose as the router."""
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    alt = ",".join(f"IP:{s}" if re.fullmatch(r"[0-9.]+|[0-9a-fA-F:]+:[0-9a-fA-F:]*", s) else f"DNS:{s}" for s in sans)
    usage = "serverAuth,clientAuth" if name == "router" else "clientAuth"
    (folder / "ext.cnf").write_text(
        "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\n"
        f"extendedKeyUsage={usage}\nsubjectAltName={alt}\n")
    openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
            "-keyout", "key.pem", "-out", "req.csr", "-subj", f"/CN={name}", cwd=folder)
    openssl("x509", "-req", "-in", "req.csr", "-CA", "../ca.pem", "-CAkey", "../ca-key.pem",
            "-set_serial", str(secrets.randbits(63)), "-days", str(days), "-extfile", "ext.cnf", "-out", "cert.pem",
            cwd=folder)
    for scratch in ("req.csr", "ext.cnf"):
        (folder / scratch).unlink()
    shutil.copyfile(out / "ca.pem", folder / "ca.pem")
    return folder


def fill(template: str, values: dict[str, str]) -> str:
    for key, value in values.items():
        template = template.replace("${" + key + "}", value)
    left = re.findall(r"\$\{[A-Z_]+\}", template)
    if left:
        raise FleetError(f"template fields left unfilled: {sorted(set(left))}")
    return template


# ------------------------------------------------------------------------------------------ access control
# Flows are the router's: ingress = what a device sends in, egress = what the router hands it. Zenoh matches a
# message's key expression against a rule's by inclusion, so wildcard declarations (the learner's
# pvp4real/robot/*/step) need wildcard rules on the side that only *sees* them (egress declare_subscriber).
WATCH = ["declare_liveliness_subscriber", "liveliness_query"]


def allow(rule_id: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": key_exprs}


def learner_rules() -> list[dict]:
    """Publishes weights + durable watermarks, answers their queries, holds its token; reads every robot's
    Steps, Status and Takeovers (the Takeovers back the human labels: learner/labels.py)."""
    robots, policy = f"{ROBOT}/*", f"{POLICY}/*"
    streams = [f"{robots}/step", f"{robots}/status", f"{robots}/takeover"]
    outputs, token = [f"{policy}/weights", f"{policy}/durable/**"], [f"{policy}/alive/learner"]
    return [allow("learner-publish", "ingress", ["put", "reply", "declare_queryable"], outputs),
            allow("learner-token", "ingress", ["liveliness_token"], token),
            allow("learner-subscribe", "ingress", ["declare_subscriber"], streams),
            allow("learner-watch", "ingress", WATCH, [f"{robots}/alive/**"]),
            allow("learner-receive", "egress", ["put"], streams),
            allow("learner-see", "egress", ["liveliness_token", "reply"], [f"{robots}/alive/**"]),
            allow("learner-serve", "egress", ["query", "declare_subscriber"], outputs),
            allow("learner-watched", "egress", ["declare_liveliness_subscriber"], token)]


def robot_rules(r: str) -> list[dict]:
    """Publishes its Steps, Status, SimState and its alive/actor token; reads its takeover, the weights and its
    own durable watermark, and watches its teleops' and the learner's tokens. Nothing of another robot."""
    own, policy = f"{ROBOT}/{r}", f"{POLICY}/*"
    answered = [f"{policy}/weights", f"{policy}/durable/{r}"]
    inputs = [f"{own}/takeover", *answered]
    return [allow(f"{r}-publish", "ingress", ["put"], [f"{own}/step", f"{own}/status", f"{own}/sim/state"]),
            allow(f"{r}-token", "ingress", ["liveliness_token"], [f"{own}/alive/actor"]),
            allow(f"{r}-subscribe", "ingress", ["declare_subscriber"], inputs),
            allow(f"{r}-query", "ingress", ["query"], answered),
            allow(f"{r}-watch", "ingress", WATCH, [f"{own}/alive/**", f"{policy}/alive/learner"]),
            allow(f"{r}-receive", "egress", ["put"], inputs),
            allow(f"{r}-answers", "egress", ["reply", "declare_queryable"], answered),
            allow(f"{r}-see", "egress", ["liveliness_token", "reply"],
                  [f"{own}/alive/teleop/*", f"{policy}/alive/learner"]),
            # without these a robot never hears of the subscriptions to its streams: its publishers never match
            # and its Steps stay in the spool
            allow(f"{r}-listeners", "egress", ["declare_subscriber"],
                  [f"{ROBOT}/*/step", f"{ROBOT}/*/status", f"{ROBOT}/*/sim/state"]),
            allow(f"{r}-watchers", "egress", ["declare_liveliness_subscriber"], [f"{ROBOT}/*/alive/**"])]


def teleop_rules(robots: list[str]) -> list[dict]:
    """Publishes Takeovers and its alive/teleop/<teleop> tokens for the robots it is given; reads their Status
    (and SimState, for the simulated human) and watches their tokens."""
    mine = [f"{ROBOT}/{r}" for r in robots]
    reads = [k for m in mine for k in (f"{m}/status", f"{m}/sim/state")]
    alive = [f"{m}/alive/**" for m in mine]
    return [allow("teleop-publish", "ingress", ["put"], [f"{m}/takeover" for m in mine]),
            allow("teleop-token", "ingress", ["liveliness_token"], [f"{m}/alive/teleop/*" for m in mine]),
            allow("teleop-subscribe", "ingress", ["declare_subscriber"], reads),
            allow("teleop-watch", "ingress", WATCH, alive),
            allow("teleop-receive", "egress", ["put"], reads),
            allow("teleop-see", "egress", ["liveliness_token", "reply"], alive),
            allow("teleop-listeners", "egress", ["declare_subscriber"], [f"{ROBOT}/*/takeover"]),
            allow("teleop-watchers", "egress", ["declare_liveliness_subscriber"], [f"{ROBOT}/*/alive/**"])]


def access_control(state: dict) -> dict[str, str]:
    """The ACL's rules, subjects and policies for the devices of `state` (revoked ones are absent), as JSON to
    splice into the router template. A subject is a certificate CN *and* a user name: both must match."""
    groups: list[tuple[str, list[dict]]] = []
    if "learner" in state["devices"]:
        groups.append(("learner", learner_rules()))
    if "teleop" in state["devices"] and state["teleop_robots"]:
        groups.append(("teleop", teleop_rules(state["teleop_robots"])))
    groups += [(r, robot_rules(r)) for r in state["robots"]]
    rules = [rule for _, group in groups for rule in group]
    subjects = [{"id": name, "cert_common_names": [name], "usernames": [name]} for name, _ in groups]
    policies = [{"rules": [rule["id"] for rule in group], "subjects": [name]} for name, group in groups]

    def splice(items: list[dict]) -> str:
        return ",\n      ".join(json.dumps(i) for i in items)

    return {'"${ACL_RULES}"': splice(rules), '"${ACL_SUBJECTS}"': splice(subjects),
            '"${ACL_POLICIES}"': splice(policies)}


# ------------------------------------------------------------------------------------------ files
def write_router(out: Path, state: dict, passwords: dict[str, str]) -> None:
    """router/zenoh.json5 (its own password inside) and router/credentials.txt (every device's): both 0600."""
    folder = out / "router"
    text = (TEMPLATES / "router.json5").read_text()
    for marker, json_items in access_control(state).items():
        text = text.replace(marker, json_items)
    install = state["install_dir"]
    directory = str(Path(install) / "router" if install else folder.resolve())
    write_private(folder / "zenoh.json5", fill(text, {"PORT": str(state["port"]), "DIR": directory,
                                                      "PASSWORD": passwords["router"]}))
    write_private(folder / "credentials.txt", "".join(f"{name}:{pw}\n" for name, pw in passwords.items()
                                                       if name != "router" and name in state["devices"]))


def write_client(out: Path, name: str, password: str, state: dict) -> None:
    folder = out / name
    text = (TEMPLATES / "client.json5").read_text()
    # the laptop holds router/, learner/ and teleop/ side by side; a robot holds only its own folder's files
    install, router, port = state["install_dir"], state["hosts"][0], state["port"]
    directory = str((Path(install) / name if name in LAPTOP_DEVICES else Path(install)) if install
                    else folder.resolve())
    write_private(folder / "zenoh.json5", fill(text, {"ROUTER": router, "PORT": str(port), "DIR": directory,
                                                      "NAME": name, "PASSWORD": password}))
    if name not in LAPTOP_DEVICES:
        write_private(folder / "actor.env", f"PVP4REAL_ROBOT={name}\nPVP4REAL_CONNECT=tls/{router}:{port}\n")


def read_credentials(out: Path) -> dict[str, str]:
    """Every device's password from router/credentials.txt, plus the router's own from router/zenoh.json5."""
    try:
        lines = (out / "router" / "credentials.txt").read_text().splitlines()
        own = re.search(r'password: "([^"]+)"', (out / "router" / "zenoh.json5").read_text())
    except OSError as exc:
        raise FleetError(f"{out}: no router credentials to revoke from ({exc})") from None
    if own is None:
        raise FleetError(f"{out / 'router' / 'zenoh.json5'}: no router password in it")
    return {**dict(line.split(":", 1) for line in lines if ":" in line), "router": own.group(1)}


def load_state(out: Path) -> dict:
    try:
        return json.loads((out / STATE).read_text())
    except (OSError, ValueError) as exc:
        raise FleetError(f"{out / STATE}: not a fleet folder made by this script ({exc})") from None


# ------------------------------------------------------------------------------------------ commands
def check_ids(robots: list[str], hosts: list[str], teleop_robots: list[str]) -> str:
    """Why these ids cannot make a fleet ("" when they can)."""
    bad = [r for r in robots if not ID_PATTERN.match(r) or r in LAPTOP_DEVICES]
    if bad or not robots:
        return f"robot ids must be [A-Za-z0-9_-]+ and not {LAPTOP_DEVICES}: {bad or 'none given'}"
    twice = sorted({r for r in robots if robots.count(r) > 1})
    if twice:
        return f"robot ids given twice: {twice}"
    names = {h.lower() for h in (*hosts, *ALWAYS_ROUTER_HOSTS)}
    clash = [r for r in robots if r.lower() in names]
    if clash:  # a device named like the router's host would carry that name in its certificate
        return f"robot ids equal to a router host name ({', '.join(sorted(names))}): {clash}"
    unknown = [r for r in teleop_robots if r not in robots]
    if unknown:
        return f"--teleop-robot ids that are not --robot ids: {unknown}"
    return ""


def make_fleet(args: argparse.Namespace) -> str:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    hosts = args.router_host or ["localhost"]
    state = {"robots": list(args.robot), "teleop_robots": list(args.teleop_robot or args.robot), "hosts": hosts,
             "port": args.port, "install_dir": None if args.in_place else str(args.install_dir),
             "devices": [*LAPTOP_DEVICES, *args.robot]}
    make_ca(out, args.days * 4)
    passwords = {name: secrets.token_urlsafe(18) for name in state["devices"]}  # 144 random bits each
    issue(out, "router", sorted({*hosts, *ALWAYS_ROUTER_HOSTS}), args.days)
    for name in passwords:
        if name != "router":
            issue(out, name, [name], args.days)
    write_router(out, state, passwords)
    for name, password in passwords.items():
        if name != "router":
            write_client(out, name, password, state)
    write_private(out / STATE, json.dumps(state, indent=1) + "\n")
    return (f"fleet in {out}: CA, router ({', '.join(hosts)}:{args.port}), learner, teleop (driving "
            f"{', '.join(state['teleop_robots'])}), robots {', '.join(args.robot)}")


def revoke(out: Path, device: str) -> str:
    """Removes `device` from the router's credentials and ACL (its password and subject are gone: its still
    CA-signed certificate gets through TLS but its login is refused) and deletes its folder."""
    state = load_state(out)
    if device == "router" or device not in state["devices"]:
        raise FleetError(f"--revoke {device}: not a device of this fleet ({', '.join(state['devices'][1:])})")
    passwords = read_credentials(out)
    state["devices"].remove(device)
    state["robots"] = [r for r in state["robots"] if r != device]
    state["teleop_robots"] = [r for r in state["teleop_robots"] if r != device]
    state.setdefault("revoked", []).append(device)
    write_router(out, state, passwords)
    write_private(out / STATE, json.dumps(state, indent=1) + "\n")
    shutil.rmtree(out / device, ignore_errors=True)
    return f"revoked {device}: reinstall {out / 'router'} on the laptop and restart the router"


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="folder to write (created)")
    p.add_argument("--robot", action="append", default=[], help="a robot id (repeatable): its key subtree")
    p.add_argument("--teleop-robot", action="append", default=[],
                   help="a robot the teleop may drive (repeatable; default: every --robot)")
    p.add_argument("--router-host", action="append", default=[],
                   help="name or IP the devices dial (repeatable: all go into the router certificate; first is used)")
    p.add_argument("--port", type=int, default=7447)
    p.add_argument("--days", type=int, default=825, help="certificate lifetime")
    p.add_argument("--install-dir", type=Path, default=Path("/etc/pvp4real"), help="where each folder is copied")
    p.add_argument("--in-place", action="store_true", help="configs name the generated folders themselves")
    p.add_argument("--revoke", metavar="DEVICE", default=None,
                   help="remove this device (a robot id, teleop or learner) from --out's router config instead")
    args = p.parse_args(argv)
    if args.revoke is None:
        problem = check_ids(args.robot, args.router_host or ["localhost"], args.teleop_robot)
        if problem:
            p.error(problem)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if shutil.which("openssl") is None and args.revoke is None:
        print("fleet.py: needs the openssl command (apt install openssl)", file=sys.stderr)
        return 2
    os.umask(0o077)  # every file and folder this run creates (openssl's keys included) is private from birth
    try:
        print(revoke(args.out, args.revoke) if args.revoke else make_fleet(args))
    except FleetError as exc:
        print(f"fleet.py: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
