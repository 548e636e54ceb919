#!/usr/bin/env python3
"""Write a Mosquitto config, password file (via mosquitto_passwd) and the fleet ACL into a directory.

usage: mosquitto_setup.py OUT_DIR --port 1883 --fleet default --user lead:secret --user r1:pw --user master:pw
then:  mosquitto -c OUT_DIR/mosquitto.conf
"""
from __future__ import annotations

import argparse
import getpass
import shutil
import subprocess
import sys
from pathlib import Path
from string import Template

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent.parent / "host"))

from assistloc_host.fleet.acl import fleet_rules, render_mosquitto_acl  # noqa: E402


def write_password_file(path: Path, users: dict[str, str]) -> None:
    """Hash the passwords with mosquitto_passwd (-b batch mode); the first call creates the file (-c)."""
    tool = shutil.which("mosquitto_passwd")
    if tool is None:
        raise FileNotFoundError("mosquitto_passwd not found: apt-get install mosquitto")
    path.unlink(missing_ok=True)
    path.touch(mode=0o600)
    for user, password in users.items():
        subprocess.run([tool, "-b", str(path), user, password], check=True, capture_output=True)


def write_broker_files(out_dir: Path, port: int, users: dict[str, str], fleet: str = "default",
                       lead_user: str = "lead", master_user: str = "master") -> Path:
    """Config, password file and ACL for one broker; returns the config path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    pw, acl, conf = out_dir / "passwd", out_dir / "acl", out_dir / "mosquitto.conf"
    write_password_file(pw, users)
    acl.write_text(render_mosquitto_acl(fleet_rules(fleet, lead_user, master_user)))
    conf.write_text(Template((HERE / "mosquitto.conf.template").read_text())
                    .substitute(port=port, password_file=pw, acl_file=acl, user=getpass.getuser()))
    return conf


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--port", type=int, default=1883)
    ap.add_argument("--fleet", default="default")
    ap.add_argument("--user", action="append", default=[], metavar="NAME:PASSWORD")
    args = ap.parse_args()
    users = {}
    for item in args.user:
        name, sep, password = item.partition(":")
        if not sep or not name:
            ap.error(f"--user {item!r} must be NAME:PASSWORD")
        users[name] = password
    print(write_broker_files(args.out_dir, args.port, users, args.fleet))
    return 0


if __name__ == "__main__":
    sys.exit(main())
