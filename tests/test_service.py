"""systemd/mavrl-flight.service verifies with systemd-analyze (ExecStart pointed at this environment's real `mavrl`),
and `mavrl service install|uninstall --root DIR` stages the unit, /etc/mavrl/drone.toml and mavrl.env, printing
(not running) the system commands."""

import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from mavrl_deploy.cli import main
from mavrl_deploy.commands.service_cmd import ServiceError, default_exec, render_unit, template_path
from mavrl_deploy.config import load_config

SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(SYSTEMD_ANALYZE is None, reason="systemd-analyze is not installed (Debian: apt-get "
                                                                   "install systemd); the unit cannot be verified here")


def _verify(unit: Path) -> subprocess.CompletedProcess:
    return subprocess.run([SYSTEMD_ANALYZE, "verify", str(unit)], capture_output=True, text=True, timeout=60)


def test_shipped_unit_has_the_required_settings():
    text = template_path().read_text()
    for line in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "User=mavrl", "StateDirectory=mavrl",
                 "CacheDirectory=mavrl", "NUMBA_CACHE_DIR=/var/cache/mavrl/numba",
                 "LogsDirectory=mavrl", "NoNewPrivileges=yes", "ProtectSystem=strict", "ProtectHome=yes", "PrivateTmp=yes",
                 "DeviceAllow=char-usb_device", "DeviceAllow=/dev/ttyTHS1", "--config /etc/mavrl/drone.toml"):
        assert line in text, line


@needs_analyze
def test_unit_verifies_with_the_real_mavrl(tmp_path):
    unit = tmp_path / "mavrl-flight.service"
    unit.write_text(render_unit(template_path().read_text(), default_exec(), "mavrl"))
    res = _verify(unit)
    assert res.returncode == 0, res.stdout + res.stderr
    # The check is real: a missing program fails it.
    bad = tmp_path / "bad" / "mavrl-flight.service"
    bad.parent.mkdir()
    bad.write_text(render_unit(template_path().read_text(), tmp_path / "no-such-mavrl", "mavrl"))
    res = _verify(bad)
    assert res.returncode != 0 and "no-such-mavrl" in (res.stdout + res.stderr)


def test_render_unit_sets_exec_user_and_goal():
    unit = render_unit(template_path().read_text(), "/usr/local/bin/mavrl", "pilot")
    exec_line = next(ln for ln in unit.splitlines() if ln.startswith("ExecStart="))
    assert exec_line.startswith("ExecStart=/usr/local/bin/mavrl fly --config /etc/mavrl/drone.toml")
    assert exec_line.split().count("--goal") == 1 and "--goal $MAVRL_GOAL" in exec_line
    assert "User=pilot" in unit and "Group=pilot" in unit
    with pytest.raises(ServiceError, match="absolute path"):
        render_unit(template_path().read_text(), "mavrl", "mavrl")
    with pytest.raises(ServiceError, match="plain user name"):
        render_unit(template_path().read_text(), "/usr/bin/mavrl", "x; rm -rf /")


def test_service_install_and_uninstall_under_root(tmp_path, capsys):
    root = tmp_path / "root"
    assert main(["service", "install", "--root", str(root)]) == 1   # no goal anywhere: refused, nothing written
    assert "MAVRL_GOAL" in capsys.readouterr().err
    assert not (root / "etc/systemd/system/mavrl-flight.service").exists()

    assert main(["service", "install", "--root", str(root), "--user", "mavrl", "--goal", "0", "30", "2.5"]) == 0
    out = capsys.readouterr().out
    unit = root / "etc/systemd/system/mavrl-flight.service"
    text = unit.read_text()
    assert f"ExecStart={Path(sys.executable).parent / 'mavrl'} fly" in text
    assert stat.S_IMODE(unit.stat().st_mode) == 0o644
    etc = root / "etc/mavrl"
    assert stat.S_IMODE(etc.stat().st_mode) == 0o750
    assert load_config(etc / "drone.toml").name == "my-5inch"      # the documented template, loadable
    assert 'MAVRL_GOAL="0 30 2.5"' in (etc / "mavrl.env").read_text()
    for cmd in ("would run: systemctl daemon-reload", "would run: systemctl enable mavrl-flight.service", "useradd --system"):
        assert cmd in out
    assert "run: systemctl" not in out.replace("would run: systemctl", "")   # nothing ran

    # A second install keeps the operator's config and goal unless told otherwise.
    (etc / "drone.toml").write_text((etc / "drone.toml").read_text().replace('name = "my-5inch"', 'name = "edited"'))
    assert main(["service", "install", "--root", str(root)]) == 0
    assert load_config(etc / "drone.toml").name == "edited"
    assert "kept" in capsys.readouterr().out
    if SYSTEMD_ANALYZE:
        res = _verify(unit)
        assert res.returncode == 0, res.stdout + res.stderr

    assert main(["service", "uninstall", "--root", str(root)]) == 0
    out = capsys.readouterr().out
    assert not unit.exists() and (etc / "drone.toml").exists()       # config stays
    assert "would run: systemctl disable --now mavrl-flight.service" in out
    assert main(["service", "uninstall", "--root", str(root), "--purge"]) == 0
    assert not etc.exists()


def test_install_refuses_a_bad_config(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[airframe]\nmass_kg = -1\n")
    assert main(["service", "install", "--root", str(tmp_path / "r"), "--config", str(bad), "--goal", "0", "0", "2"]) == 1
    assert "airframe.mass_kg" in capsys.readouterr().err
    assert not (tmp_path / "r/etc/systemd/system/mavrl-flight.service").exists()


# --- hardening: the unit's exposure, the service user, the goal, re-installing over the installed file ----------------

def _security_score(unit: Path) -> float | None:
    """systemd-analyze security's overall exposure of a unit file, or None where this systemd cannot score a file."""
    res = subprocess.run([SYSTEMD_ANALYZE, "security", "--offline=yes", "--no-pager", str(unit)], capture_output=True,
                         text=True, timeout=60)
    found = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", res.stdout + res.stderr)
    return float(found.group(1)) if found else None


@needs_analyze
def test_unit_exposure_is_ok_in_systemd_analyze_security(tmp_path):
    unit = tmp_path / "mavrl-flight.service"
    unit.write_text(render_unit(template_path().read_text(), default_exec(), "mavrl"))
    score = _security_score(unit)
    if score is None:
        pytest.skip("this systemd-analyze has no `security --offline=yes` (systemd 250 or newer scores unit files)")
    assert score <= 3.5, f"systemd-analyze security: {score} (3.5 or lower is OK)"
    # The score is the unit's: without the hardening block the same file scores worse.
    bare = tmp_path / "bare" / "mavrl-flight.service"
    bare.parent.mkdir()
    keep = ("Type=", "NotifyAccess=", "ExecStart=", "User=", "Group=", "[", "Description=")
    bare.write_text("\n".join(ln for ln in unit.read_text().splitlines() if ln.startswith(keep)) + "\n")
    assert _security_score(bare) > 5.0


def test_shipped_unit_has_the_hardening_settings():
    text = template_path().read_text()
    for line in ("ProtectClock=yes", "ProtectKernelLogs=yes", "RestrictNamespaces=yes", "SystemCallFilter=@system-service",
                 "CapabilityBoundingSet=\n", "UMask=0027", "SystemCallArchitectures=native", "DevicePolicy=closed",
                 "DeviceAllow=char-video4linux", "RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6 AF_NETLINK"):
        assert line in text, line


@pytest.mark.parametrize("user", ["root"])
def test_install_refuses_root_as_the_service_user(tmp_path, capsys, user):
    root = tmp_path / "root"
    assert main(["service", "install", "--root", str(root), "--user", user, "--goal", "0", "30", "2.5"]) == 1
    err = capsys.readouterr().err
    assert "--user root" in err and "must not run as root" in err
    assert not (root / "etc/systemd/system/mavrl-flight.service").exists()
    with pytest.raises(ServiceError, match="must not run as root"):
        render_unit(template_path().read_text(), "/usr/bin/mavrl", "root")


def test_a_user_with_uid_0_is_refused(monkeypatch):
    import pwd

    from mavrl_deploy.commands.service_cmd import check_service_user

    real = pwd.getpwnam
    monkeypatch.setattr(pwd, "getpwnam", lambda name: real("root") if name == "toor" else real(name))
    with pytest.raises(ServiceError, match="'toor' has uid 0"):
        check_service_user("toor")


@pytest.mark.parametrize("goal", [["nan", "10", "2"], ["0", "inf", "2"], ["1e999", "0", "2"]])
def test_install_refuses_a_goal_that_is_not_finite(tmp_path, goal):
    root = tmp_path / "root"
    res = subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "service", "install", "--root", str(root),
                          "--goal", *goal], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    bad = next(g for g in goal if g not in ("0", "10", "2"))
    assert "--goal" in res.stderr and repr(bad) in res.stderr, res.stderr
    assert not root.exists()
    from mavrl_deploy.commands.service_cmd import install

    with pytest.raises(ServiceError, match="three finite numbers"):
        install(root, "mavrl", None, Path(sys.executable), False, (float("nan"), 0.0, 2.0))
    assert not root.exists()


def test_goal_is_written_exactly(tmp_path, capsys):
    root = tmp_path / "root"
    assert main(["service", "install", "--root", str(root), "--goal", "0.123456789", "-30.5", "1e-07"]) == 0
    env = (root / "etc/mavrl/mavrl.env").read_text()
    assert 'MAVRL_GOAL="0.123456789 -30.5 1e-07"' in env, env


def test_force_with_the_installed_file_as_config_keeps_it(tmp_path, capsys):
    root = tmp_path / "root"
    assert main(["service", "install", "--root", str(root), "--goal", "0", "30", "2.5"]) == 0
    installed = root / "etc/mavrl/drone.toml"
    before = installed.read_bytes()
    assert main(["service", "install", "--root", str(root), "--force", "--config", str(installed)]) == 0
    assert "it is the --config given" in capsys.readouterr().out
    assert installed.read_bytes() == before


# The unit's SystemCallFilter= as systemd applies it: an allow-list, EPERM for the rest (SystemCallErrorNumber=).
_SECCOMP_EXEC = r"""
import ctypes, os, sys
lib = ctypes.CDLL("libseccomp.so.2", use_errno=True)
lib.seccomp_init.restype = ctypes.c_void_p
lib.seccomp_init.argtypes = [ctypes.c_uint32]
lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
lib.seccomp_rule_add.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint]
lib.seccomp_load.argtypes = [ctypes.c_void_p]
ctx = lib.seccomp_init(0x00050000 | 1)                  # SCMP_ACT_ERRNO(EPERM)
for name in open(sys.argv[1]).read().split():
    nr = lib.seccomp_syscall_resolve_name(name.encode())
    if nr >= 0:
        lib.seccomp_rule_add(ctx, 0x7fff0000, nr, 0)    # SCMP_ACT_ALLOW
if lib.seccomp_load(ctx) != 0:
    sys.exit("seccomp_load failed")
os.umask(int(sys.argv[2], 8))
os.execv(sys.argv[3], sys.argv[3:])
"""


def _unit_syscall_allow_list(unit_text: str) -> set[str]:
    """The system calls the unit's SystemCallFilter= lines allow, with systemd-analyze's own group tables."""
    table = subprocess.run([SYSTEMD_ANALYZE, "syscall-filter", "--no-pager"], capture_output=True, text=True,
                           timeout=60).stdout
    groups: dict[str, list[str]] = {}
    current = None
    for line in table.splitlines():
        if line.startswith("@"):
            current = line.strip()
            groups[current] = []
        elif current and line.strip() and not line.strip().startswith("#"):
            groups[current].append(line.strip())

    def expand(names) -> set[str]:
        out: set[str] = set()
        for n in names:
            out |= expand(groups.get(n, ())) if n.startswith("@") else {n}
        return out

    allowed: set[str] = set()
    for line in unit_text.splitlines():
        if line.startswith("SystemCallFilter="):
            value = line.split("=", 1)[1]
            if value.startswith("~"):
                allowed -= expand(value[1:].split())
            else:
                allowed |= expand(value.split())
    return allowed


@needs_analyze
@pytest.mark.slow
def test_the_daemon_flies_under_the_units_syscall_filter_without_capabilities(tmp_path):
    """No systemd runs as PID 1 here, so the unit's process sandbox is rebuilt from its own lines: its syscall
    allow-list (libseccomp, EPERM for the rest), its UMask=, and an empty capability bounding set (setpriv). The
    daemon's loop (`mavrl dry-run --lockstep`: MAVLink over UDP, camera, ONNX Runtime, numba, the compiled MPC
    loaded with ctypes, the MCAP writer) takes off and lands under it. The filter is real: chroot() answers EPERM
    under it and ENOENT without it."""
    import ctypes.util

    if shutil.which("setpriv") is None or ctypes.util.find_library("seccomp") is None:
        pytest.skip("needs setpriv (util-linux) and libseccomp to rebuild the unit's sandbox")
    unit = template_path().read_text()
    allow = tmp_path / "allow.txt"
    allow.write_text("\n".join(sorted(_unit_syscall_allow_list(unit))))
    umask = re.search(r"^UMask=(\d+)$", unit, re.M).group(1)
    loader = tmp_path / "seccomp_exec.py"
    loader.write_text(_SECCOMP_EXEC)
    sandbox = ["setpriv", "--bounding-set=-all", "--inh-caps=-all", "--ambient-caps=-all", sys.executable, str(loader),
               str(allow), umask, sys.executable]
    probe = "import os\ntry:\n    os.chroot('/nonexistent')\nexcept OSError as e:\n    print(e.errno)"
    import errno

    assert subprocess.run(sandbox + ["-c", probe], capture_output=True, text=True).stdout.strip() == str(errno.EPERM)
    assert subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True).stdout.strip() == str(errno.ENOENT)

    from sim_bridge.world.generator import generate_world

    world = tmp_path / "empty.json"
    generate_world(1, obstacle_free=True).save(world)
    cache = tmp_path / "cache"
    cache.mkdir(mode=0o700)
    env = {**os.environ, "XDG_CACHE_HOME": str(cache), "NUMBA_CACHE_DIR": str(cache / "numba"),
           "PYTHONPATH": str(template_path().parent.parent)}
    out = tmp_path / "run"
    res = subprocess.run(sandbox + ["-m", "mavrl_deploy.cli", "dry-run", "--lockstep", "--world", str(world),
                                    "--goal", "4", "0", "2.5", "--max-flight-s", "12", "--out", str(out)],
                         capture_output=True, text=True, env=env, timeout=900)
    printed = res.stdout + res.stderr
    assert "Traceback" not in printed and "Operation not permitted" not in printed, printed[-3000:]
    from mavrl_deploy.flightlog.reader import FlightLogReader

    with FlightLogReader(out / "flight.mcap") as reader:
        codes = [e["code"] for e in reader.events()]
        complete = reader.summary().complete
    assert "takeoff_done" in codes and complete, (codes, printed[-3000:])
    assert "final phase done" in printed, printed[-3000:]
    assert list((cache / "mavrl" / "mpc").glob("mavrl_mpc_*.so")), "the MPC was compiled and loaded in the sandbox"
    assert stat.S_IMODE((out / "flight.mcap").stat().st_mode) & 0o007 == 0      # UMask=0027: not world-readable


def test_install_refuses_an_auto_arming_config_unless_allowed_and_that_unit_never_restarts(tmp_path, capsys):
    from mavrl_deploy.config import SIM_CONFIG_PATH, load_drone_config

    assert load_drone_config(SIM_CONFIG_PATH).flight.start == "auto"
    root = tmp_path / "root"
    args = ["service", "install", "--root", str(root), "--goal", "0", "30", "2.5", "--config", str(SIM_CONFIG_PATH)]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert 'start = "auto"' in err and "--allow-auto-arm" in err
    assert not (root / "etc/systemd/system/mavrl-flight.service").exists()
    assert main([*args, "--allow-auto-arm"]) == 0
    text = (root / "etc/systemd/system/mavrl-flight.service").read_text()
    assert "\nRestart=no\n" in text and "Restart=on-failure" not in text
    # The shipped example waits for its pilot: the unit restarts a stalled daemon (which commands nothing until the
    # pilot engages again: tests/test_engage.py).
    other = tmp_path / "other"
    assert main(["service", "install", "--root", str(other), "--goal", "0", "30", "2.5"]) == 0
    assert load_drone_config(other / "etc/mavrl/drone.toml").flight.start == "pilot"
    assert "\nRestart=on-failure\n" in (other / "etc/systemd/system/mavrl-flight.service").read_text()
