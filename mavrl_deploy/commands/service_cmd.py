"""`mavrl service install|uninstall`: put systemd/mavrl-flight.service and /etc/mavrl/drone.toml in place for this
install of mavrl (ExecStart = this environment's `mavrl`), and run or print the systemctl steps."""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from mavrl_deploy.commands.argtypes import finite_float

UNIT_NAME = "mavrl-flight.service"
# `mavrl fly` needs --goal; the unit reads it from /etc/mavrl/mavrl.env (EnvironmentFile=). Unbraced $VAR in
# ExecStart splits on whitespace (systemd.service(5) "Command lines"), so MAVRL_GOAL="E N U" gives three arguments.
GOAL_ARG = "--goal $MAVRL_GOAL"
ENV_FILE = "/etc/mavrl/mavrl.env"


class ServiceError(RuntimeError):
    """The unit template is missing, a path is wrong, or a system command failed (names it)."""


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("service", help="install or remove the mavrl-flight systemd service",
                       description="Install: writes ROOT/etc/systemd/system/mavrl-flight.service with ExecStart set to "
                                   "this environment's mavrl, creates ROOT/etc/mavrl/ with drone.toml (kept if "
                                   "present), then runs useradd/chown/systemctl (with --root: only prints them).")
    s = p.add_subparsers(dest="service_cmd", required=True, metavar="{install,uninstall}")
    for name, helptext in (("install", "write the unit and /etc/mavrl/drone.toml, enable the service"),
                           ("uninstall", "disable the service and remove the unit (the config stays)")):
        c = s.add_parser(name, help=helptext)
        c.add_argument("--root", default=None, help="install under this directory instead of / and only print the "
                                                    "system commands (for tests and image builds)")
        c.add_argument("--user", default="mavrl", help="the service user (created if missing; default mavrl)")
        if name == "install":
            c.add_argument("--config", default=None, help="calibration file to install as /etc/mavrl/drone.toml "
                                                          "(default calibration/example-5inch.toml)")
            c.add_argument("--exec", dest="exec_path", default=None,
                           help="the mavrl executable for ExecStart (default: the one next to this Python)")
            c.add_argument("--goal", nargs=3, type=finite_float, metavar=("E", "N", "U"), default=None,
                           help="mission goal (local ENU, m) written to /etc/mavrl/mavrl.env as MAVRL_GOAL; needed "
                                "unless that file already sets it")
            c.add_argument("--force", action="store_true", help="overwrite an existing /etc/mavrl/drone.toml")
            c.add_argument("--allow-auto-arm", action="store_true",
                           help="install a config with [flight] start = \"auto\" (the daemon arms and takes off by "
                                "itself at boot); refused without this flag. Such a unit never restarts by itself.")
            c.set_defaults(func=_install)
        else:
            c.add_argument("--purge", action="store_true", help="also remove /etc/mavrl/")
            c.set_defaults(func=_uninstall)


def template_path() -> Path:
    from mavrl_deploy.config import PACKAGE_ROOT

    return PACKAGE_ROOT / "systemd" / UNIT_NAME


def default_exec() -> Path:
    """This environment's `mavrl` console script (next to sys.executable; else on PATH)."""
    here = Path(sys.executable).parent / "mavrl"
    if here.is_file():
        return here
    found = shutil.which("mavrl")
    if found:
        return Path(found)
    raise ServiceError(f"no `mavrl` executable next to {sys.executable} or on PATH; install the package "
                       "(pip install -e .) or pass --exec")


def render_unit(template: str, exec_path: str | Path, user: str) -> str:
    """The unit text with ExecStart's program and User/Group set (everything else as shipped)."""
    exec_path = str(exec_path)
    if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,31}", user):
        raise ServiceError(f"--user {user!r}: expected a plain user name (letters, digits, _ . -)")
    check_service_user(user)
    if not os.path.isabs(exec_path) or any(c.isspace() for c in exec_path):
        raise ServiceError(f"ExecStart program {exec_path!r}: expected an absolute path without spaces")
    out, found = [], False
    for line in template.splitlines():
        if line.startswith("ExecStart="):
            _, _, rest = line[len("ExecStart="):].partition(" ")
            if "--goal" not in rest.split():
                rest = f"{rest} {GOAL_ARG}".strip()
            line = f"ExecStart={exec_path} {rest}".rstrip()
            found = True
        elif line.startswith("User="):
            line = f"User={user}"
        elif line.startswith("Group="):
            line = f"Group={user}"
        out.append(line)
    if not found:
        raise ServiceError(f"{template_path()}: no ExecStart= line in the unit template")
    return "\n".join(out) + "\n"


def check_service_user(user: str) -> None:
    """The daemon never runs as root: a flaw in its MAVLink, camera or config parsing would own the drone's computer."""
    import pwd

    if user == "root":
        raise ServiceError("--user root: the flight daemon must not run as root; use an unprivileged user "
                           "(default mavrl, created if missing)")
    try:
        uid = pwd.getpwnam(user).pw_uid
    except KeyError:
        return      # created by useradd --system at install
    if uid == 0:
        raise ServiceError(f"--user {user!r} has uid 0 (root); use an unprivileged user")


def format_goal(goal: tuple[float, float, float]) -> str:
    """E N U as `mavrl fly --goal` reads them back exactly (shortest round-trip form, no rounding: 30, 2.5,
    0.123456789); NaN/inf refused."""
    import math

    values = [float(g) for g in goal]
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ServiceError(f"--goal {' '.join(map(str, goal))}: expected three finite numbers E N U (metres)")
    return " ".join(r[:-2] if (r := repr(v)).endswith(".0") else r for v in values)


def _write_atomically(path: Path, data: bytes, mode: int) -> None:
    tmp = path.with_name(f".{path.name}.new")
    tmp.write_bytes(data)
    tmp.chmod(mode)
    os.replace(tmp, path)


def _under(root: Path, absolute: str) -> Path:
    return root / absolute.lstrip("/")


def install_commands(user: str) -> list[list[str]]:
    return [
        ["sh", "-c", f"id -u {user} >/dev/null 2>&1 || useradd --system --no-create-home --shell /usr/sbin/nologin "
                     f"--groups dialout,plugdev,video {user}"],
        ["chown", "-R", f"root:{user}", "/etc/mavrl"],
        ["systemctl", "daemon-reload"],
        ["systemctl", "enable", UNIT_NAME],
    ]


def uninstall_commands() -> list[list[str]]:
    return [["systemctl", "disable", "--now", UNIT_NAME], ["systemctl", "daemon-reload"]]


def _run_or_print(cmds: list[list[str]], run: bool) -> None:
    for cmd in cmds:
        print(("run: " if run else "would run: ") + shlex.join(cmd))
        if run:
            res = subprocess.run(cmd, check=False)
            if res.returncode != 0:
                raise ServiceError(f"`{shlex.join(cmd)}` failed with exit code {res.returncode}")


def _env_sets_goal(path: Path) -> bool:
    if not path.is_file():
        return False
    return any(re.match(r"^\s*MAVRL_GOAL\s*=", ln) for ln in path.read_text(encoding="utf-8").splitlines())


def install(root: Path | None, user: str, config: Path | None, exec_path: Path | None, force: bool,
            goal: tuple[float, float, float] | None = None, allow_auto_arm: bool = False) -> int:
    """Write the unit and the config under root (or /), then run (root None) or print the system commands.

    The config flown at boot must wait for its pilot (`[flight] start = "pilot"`: it never arms or switches modes
    by itself, so a restart of the daemon, even mid-air, commands nothing until the pilot engages again, and it
    does not exit after a release or a failsafe). `start = "auto"` is refused unless allow_auto_arm; its unit gets
    Restart=no, so that an exit (any outcome) never starts another flight."""
    from mavrl_deploy.config import CALIBRATION_DIR, load_drone_config

    if root is None and os.geteuid() != 0:
        raise ServiceError("installing into / needs root: run it with sudo (or pass --root DIR to stage files)")
    base = root if root is not None else Path("/")
    tpl = template_path()
    if not tpl.is_file():
        raise ServiceError(f"{tpl}: unit template not found; run from a source install of mavrl")
    goal_text = format_goal(goal) if goal is not None else None
    exe = exec_path or default_exec()
    unit = render_unit(tpl.read_text(encoding="utf-8"), exe, user)
    src_cfg = config or (CALIBRATION_DIR / "example-5inch.toml")
    dst_existing = _under(base, "/etc/mavrl") / "drone.toml"
    flown = dst_existing if dst_existing.exists() and not force else Path(src_cfg)
    cfg = load_drone_config(src_cfg)   # never install a file the daemon cannot load (raises ConfigError naming it)
    start = load_drone_config(flown).flight.start if flown != Path(src_cfg) else cfg.flight.start
    if start == "auto" and not allow_auto_arm:
        raise ServiceError(f"{flown}: [flight] start = \"auto\" arms and takes off by itself as soon as the service "
                           "starts (at every boot); a service should wait for its pilot (start = \"pilot\"). "
                           "Pass --allow-auto-arm to install it anyway")
    if start == "auto":
        unit = unit.replace("Restart=on-failure", "# [flight] start = \"auto\": an exit never starts another flight\n"
                            "Restart=no")
    env_path = _under(base, ENV_FILE)
    if goal is None and not _env_sets_goal(env_path):
        raise ServiceError(f"{env_path} does not set MAVRL_GOAL and no --goal E N U was given; `mavrl fly` needs a goal")
    unit_path = _under(base, f"/etc/systemd/system/{UNIT_NAME}")
    unit_path.parent.mkdir(parents=True, exist_ok=True)
    unit_path.write_text(unit, encoding="utf-8")
    unit_path.chmod(0o644)
    print(f"wrote {unit_path} (ExecStart={exe}, User={user})")
    etc = _under(base, "/etc/mavrl")
    etc.mkdir(parents=True, exist_ok=True)
    etc.chmod(0o750)
    dst = etc / "drone.toml"
    if dst.exists() and os.path.samefile(dst, src_cfg):
        print(f"kept {dst} (it is the --config given)")
    elif dst.exists() and not force:
        print(f"kept {dst} (exists; --force overwrites it)")
    else:
        _write_atomically(dst, Path(src_cfg).read_bytes(), 0o640)
        print(f"wrote {dst} from {src_cfg}")
    if goal_text is not None:
        kept = [ln for ln in env_path.read_text(encoding="utf-8").splitlines()
                if not re.match(r"^\s*MAVRL_GOAL\s*=", ln)] if env_path.is_file() else []
        _write_atomically(env_path, ("\n".join(kept + [f'MAVRL_GOAL="{goal_text}"']) + "\n").encode(), 0o640)
        print(f"wrote {env_path} (MAVRL_GOAL = {goal_text})")
    _run_or_print(install_commands(user), run=root is None)
    print(f"start it with: systemctl start {UNIT_NAME}; follow it with: journalctl -u {UNIT_NAME} -f")
    return 0


def uninstall(root: Path | None, purge: bool) -> int:
    if root is None and os.geteuid() != 0:
        raise ServiceError("uninstalling from / needs root: run it with sudo (or pass --root DIR)")
    base = root if root is not None else Path("/")
    unit_path = _under(base, f"/etc/systemd/system/{UNIT_NAME}")
    cmds = uninstall_commands()
    _run_or_print(cmds[:1], run=root is None)   # stop before the unit file goes
    if unit_path.exists():
        unit_path.unlink()
        print(f"removed {unit_path}")
    else:
        print(f"{unit_path}: not installed")
    if purge:
        etc = _under(base, "/etc/mavrl")
        if etc.exists():
            shutil.rmtree(etc)
            print(f"removed {etc}")
    _run_or_print(cmds[1:], run=root is None)
    return 0


def _install(args: argparse.Namespace) -> int:
    try:
        return install(Path(args.root) if args.root else None, args.user, Path(args.config) if args.config else None,
                       Path(args.exec_path) if args.exec_path else None, args.force,
                       tuple(args.goal) if args.goal else None, args.allow_auto_arm)
    except ServiceError as exc:
        print(f"mavrl service install: {exc}", file=sys.stderr)
        return 1


def _uninstall(args: argparse.Namespace) -> int:
    try:
        return uninstall(Path(args.root) if args.root else None, args.purge)
    except ServiceError as exc:
        print(f"mavrl service uninstall: {exc}", file=sys.stderr)
        return 1
