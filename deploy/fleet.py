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
"""

from __future__ import annotations

import argparse
import json
import re
import secrets
import shutil
import subprocess
import sys
from pathlib import Path

TEMPLATES = Path(__file__).resolve().parent / "zenoh"
LAPTOP_DEVICES = ("router", "learner", "teleop")
ID_PATTERN = re.compile(r"^[A-Za-z0-9_-]+$")  # a robot id is one key chunk (common/topics.py)
ROBOT_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                  "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]
ROBOT_SHARED_RULES = ["read-policy-in", "read-policy-out", "see-subscribers"]


class FleetError(RuntimeError):
    pass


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
    (out / "ca-key.pem").chmod(0o600)


def issue(out: Path, name: str, sans: list[str], days: int) -> Path:
    """<out>/<name>/{key.pem, cert.pem, ca.pem}: CN = name (the router's ACL subject), for TLS server and client."""
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    alt = ",".join(f"IP:{s}" if re.fullmatch(r"[0-9.]+|[0-9a-fA-F:]+:[0-9a-fA-F:]*", s) else f"DNS:{s}" for s in sans)
    (folder / "ext.cnf").write_text(
        "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\n"
        f"extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName={alt}\n")
    openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
            "-keyout", "key.pem", "-out", "req.csr", "-subj", f"/CN={name}", cwd=folder)
    openssl("x509", "-req", "-in", "req.csr", "-CA", "../ca.pem", "-CAkey", "../ca-key.pem",
            "-set_serial", str(secrets.randbits(63)), "-days", str(days), "-extfile", "ext.cnf", "-out", "cert.pem",
            cwd=folder)
    for scratch in ("req.csr", "ext.cnf"):
        (folder / scratch).unlink()
    (folder / "key.pem").chmod(0o600)
    shutil.copyfile(out / "ca.pem", folder / "ca.pem")
    return folder


def fill(template: str, values: dict[str, str]) -> str:
    for key, value in values.items():
        template = template.replace("${" + key + "}", value)
    left = re.findall(r"\$\{[A-Z_]+\}", template)
    if left:
        raise FleetError(f"template fields left unfilled: {sorted(set(left))}")
    return template


def robot_acl(robots: list[str]) -> dict[str, str]:
    """The per-robot parts of the router's ACL, as JSON to splice into the template's arrays."""
    rules = [{"id": f"own-{r}", "messages": ROBOT_MESSAGES, "flows": ["ingress", "egress"], "permission": "allow",
              "key_exprs": [f"pvp4real/robot/{r}/**"]} for r in robots]
    subjects = [{"id": f"robot-{r}", "cert_common_names": [r], "usernames": [r]} for r in robots]
    policies = [{"rules": [f"own-{r}", *ROBOT_SHARED_RULES], "subjects": [f"robot-{r}"]} for r in robots]

    def splice(items: list[dict]) -> str:
        return ",\n      ".join(json.dumps(i) for i in items) if items else ""

    return {'"${ROBOT_RULES}"': splice(rules), '"${ROBOT_SUBJECTS}"': splice(subjects),
            '"${ROBOT_POLICIES}"': splice(policies)}


def write_router(out: Path, robots: list[str], passwords: dict[str, str], port: int, install: Path | None) -> None:
    folder = out / "router"
    text = (TEMPLATES / "router.json5").read_text()
    for marker, json_items in robot_acl(robots).items():
        text = text.replace(marker, json_items)
    directory = str(install / "router" if install else folder.resolve())
    (folder / "zenoh.json5").write_text(fill(text, {"PORT": str(port), "DIR": directory,
                                                    "PASSWORD": passwords["router"]}))
    users = "".join(f"{name}:{pw}\n" for name, pw in passwords.items() if name != "router")
    (folder / "credentials.txt").write_text(users)
    (folder / "credentials.txt").chmod(0o600)


def write_client(out: Path, name: str, password: str, router: str, port: int, install: Path | None) -> None:
    folder = out / name
    text = (TEMPLATES / "client.json5").read_text()
    # the laptop holds router/, learner/ and teleop/ side by side; a robot holds only its own folder's files
    laptop = name in LAPTOP_DEVICES
    directory = str((install / name if laptop else install) if install else folder.resolve())
    (folder / "zenoh.json5").write_text(fill(text, {"ROUTER": router, "PORT": str(port), "DIR": directory,
                                                    "NAME": name, "PASSWORD": password}))
    (folder / "zenoh.json5").chmod(0o600)  # holds the password
    if name not in LAPTOP_DEVICES:
        (folder / "actor.env").write_text(f"PVP4REAL_ROBOT={name}\nPVP4REAL_CONNECT=tls/{router}:{port}\n")


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="folder to write (created)")
    p.add_argument("--robot", action="append", default=[], help="a robot id (repeatable): its key subtree")
    p.add_argument("--router-host", action="append", default=[],
                   help="name or IP the devices dial (repeatable: all go into the router certificate; first is used)")
    p.add_argument("--port", type=int, default=7447)
    p.add_argument("--days", type=int, default=825, help="certificate lifetime")
    p.add_argument("--install-dir", type=Path, default=Path("/etc/pvp4real"), help="where each folder is copied")
    p.add_argument("--in-place", action="store_true", help="configs name the generated folders themselves")
    args = p.parse_args(argv)
    bad = [r for r in args.robot if not ID_PATTERN.match(r) or r in LAPTOP_DEVICES]
    if bad or not args.robot:
        p.error(f"robot ids must be [A-Za-z0-9_-]+ and not {LAPTOP_DEVICES}: {bad or 'none given'}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if shutil.which("openssl") is None:
        print("fleet.py: needs the openssl command (apt install openssl)", file=sys.stderr)
        return 2
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    hosts = args.router_host or ["localhost"]
    try:
        make_ca(out, args.days * 4)
        passwords = {name: secrets.token_urlsafe(18) for name in (*LAPTOP_DEVICES, *args.robot)}
        issue(out, "router", sorted({*hosts, "localhost", "127.0.0.1"}), args.days)
        for name in passwords:
            if name != "router":
                issue(out, name, [name], args.days)
        write_router(out, args.robot, passwords, args.port, None if args.in_place else args.install_dir)
        for name, password in passwords.items():
            if name != "router":
                write_client(out, name, password, hosts[0], args.port, None if args.in_place else args.install_dir)
    except FleetError as exc:
        print(f"fleet.py: {exc}", file=sys.stderr)
        return 1
    robots = ", ".join(args.robot)
    print(f"fleet in {out}: CA, router ({', '.join(hosts)}:{args.port}), learner, teleop, robots {robots}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
