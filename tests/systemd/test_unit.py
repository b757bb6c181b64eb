"""systemd/wormd.service: the directives the daemon relies on, and systemd-analyze's verdicts.

What `systemd-analyze verify` (systemd 252) needs, found by trying: the ExecStart binary must
exist and be executable ("Command ... is not executable" otherwise, exit status 1), so the
verify test runs on a copy whose ExecStart is /bin/true. It does not resolve User=/Group=
(the wormd user need not exist) and, without Documentation=man:..., has no man pages to find.
It exits 0 even after warnings such as "Unknown key", so the test also requires silence.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from controller.daemon.sdnotify import Notifier
from controller.tools.safestop import DEFAULT_TIMEOUT_S

REPO = Path(__file__).resolve().parents[2]
UNIT = REPO / "systemd" / "wormd.service"
RULES = REPO / "deploy" / "99-wormd-rs485.rules"
EXEC_START = (
    "/opt/wormd/venv/bin/wormd --config /etc/wormd/wormd.yaml --port /dev/wormd-rs485"
    " --socket /run/wormd/wormd.sock --state-dir /var/lib/wormd"
)
EXEC_STOP_POST = (
    "/opt/wormd/venv/bin/wormd-safe-stop --config /etc/wormd/wormd.yaml --port /dev/wormd-rs485"
    " --socket /run/wormd/wormd.sock"
)
MAX_EXPOSURE = 3.0


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """Sections -> key -> every value in order (systemd allows, and means, repeated keys)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    pending = ""
    for raw in text.splitlines():
        line = pending + raw.strip() if pending else raw.strip()
        pending = ""
        if not line or line[0] in "#;":
            continue
        if line.endswith("\\"):  # a continuation line
            pending = line[:-1].rstrip() + " "
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"directive outside a section: {line!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not a KEY=value line: {line!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


@pytest.fixture(scope="module")
def unit() -> dict[str, dict[str, list[str]]]:
    return parse_unit(UNIT.read_text())


def one(unit: dict[str, dict[str, list[str]]], section: str, key: str) -> str:
    values = unit[section].get(key)
    assert values is not None, f"[{section}] has no {key}="
    assert len(values) == 1, f"[{section}] {key}= is set {len(values)} times: {values}"
    return values[0]


def test_parser_handles_repeats_comments_and_continuations():
    parsed = parse_unit("# c\n[S]\nA=1\n; c\nA=2\nB=x \\\n  y\n")
    assert parsed == {"S": {"A": ["1", "2"], "B": ["x y"]}}


def test_notify_watchdog_and_restart(unit):
    assert one(unit, "Service", "Type") == "notify"
    assert one(unit, "Service", "NotifyAccess") == "main"
    assert one(unit, "Service", "WatchdogSec") == "5"
    assert one(unit, "Service", "Restart") == "on-failure"
    assert float(one(unit, "Service", "RestartSec")) > 0
    assert one(unit, "Service", "KillSignal") == "SIGTERM"
    assert float(one(unit, "Service", "TimeoutStopSec")) >= 5
    assert one(unit, "Install", "WantedBy") == "multi-user.target"


def test_the_loop_pings_within_half_the_watchdog(unit):
    # sd_watchdog_enabled(3): ping at half the timeout at most (sdnotify.py pings more often)
    watchdog_s = float(one(unit, "Service", "WatchdogSec"))
    environment = {"WATCHDOG_USEC": str(round(watchdog_s * 1_000_000))}
    interval_s = Notifier.from_environment(environment).watchdog_interval_s
    assert interval_s is not None and 0 < interval_s <= watchdog_s / 2


def test_exec_start_matches_the_directories(unit):
    exec_start = one(unit, "Service", "ExecStart")
    assert exec_start == EXEC_START
    args = exec_start.split()
    options = dict(zip(args[1::2], args[2::2], strict=True))
    runtime = one(unit, "Service", "RuntimeDirectory")
    state = one(unit, "Service", "StateDirectory")
    configuration = one(unit, "Service", "ConfigurationDirectory")
    assert (runtime, state, configuration) == ("wormd", "wormd", "wormd")
    assert Path(options["--socket"]).parent == Path("/run") / runtime
    assert Path(options["--state-dir"]) == Path("/var/lib") / state
    assert Path(options["--config"]).parent == Path("/etc") / configuration
    assert one(unit, "Service", "RuntimeDirectoryMode") == "0750"
    # the estop latch (/run/wormd/estop) must outlive a restart after a crash or an abort
    assert one(unit, "Service", "RuntimeDirectoryPreserve") == "restart"


def options_of(command: str) -> dict[str, str]:
    args = command.split()
    return dict(zip(args[1::2], args[2::2], strict=True))


def test_exec_stop_post_is_the_safe_stop_on_the_daemons_bus(unit):
    """wormd-safe-stop after every stop (controller/tools/safestop.py): the daemon's config,
    port and socket (whose directory holds the estop latch), and not "-"-prefixed, so that a
    torque off it cannot confirm leaves the unit failed."""
    exec_stop_post = one(unit, "Service", "ExecStopPost")
    assert exec_stop_post == EXEC_STOP_POST
    post, start = options_of(exec_stop_post), options_of(EXEC_START)
    assert post == {key: start[key] for key in ("--config", "--port", "--socket")}
    assert "--mode" not in post  # the default, config: it honours a clean exit's hold
    assert "ExecStop" not in unit["Service"]  # SIGTERM is the daemon's own safe stop
    # systemd bounds each ExecStopPost= command by TimeoutStopSec: the helper's own bound
    # must fit inside it with room to start Python
    assert float(one(unit, "Service", "TimeoutStopSec")) >= DEFAULT_TIMEOUT_S + 5


def test_identity_and_devices(unit):
    assert one(unit, "Service", "User") == "wormd"
    assert one(unit, "Service", "Group") == "wormd"
    # the adapter node is wormd's (the udev rule): no group that opens other serial nodes
    assert "SupplementaryGroups" not in unit["Service"]
    assert one(unit, "Service", "DevicePolicy") == "closed"
    assert unit["Service"]["DeviceAllow"] == ["/dev/wormd-rs485 rw", "char-ttyUSB rw"]
    port = dict(zip(EXEC_START.split()[1::2], EXEC_START.split()[2::2], strict=True))["--port"]
    assert unit["Service"]["DeviceAllow"][0].split()[0] == port
    assert one(unit, "Service", "UMask") == "0007"


def test_waits_for_the_adapter_device_unit(unit):
    # systemd-escape -p --suffix=device /dev/wormd-rs485
    assert r"dev-wormd\x2drs485.device" in unit["Unit"]["After"]
    assert r"dev-wormd\x2drs485.device" in unit["Unit"]["Wants"]
    assert "BindsTo" not in unit["Unit"]  # an unplugged adapter is "bus lost", not a stop


HARDENING = {
    "ProtectSystem": "strict",
    "ProtectHome": "yes",
    "PrivateTmp": "yes",
    "NoNewPrivileges": "yes",
    "RestrictAddressFamilies": "AF_UNIX",
    "CapabilityBoundingSet": "",
    "ProtectKernelTunables": "yes",
    "ProtectKernelModules": "yes",
    "ProtectKernelLogs": "yes",
    "ProtectControlGroups": "yes",
    "ProtectClock": "yes",
    "ProtectHostname": "yes",
    "ProtectProc": "invisible",
    "ProcSubset": "pid",
    "RestrictNamespaces": "yes",
    "RestrictRealtime": "yes",
    "LockPersonality": "yes",
    "MemoryDenyWriteExecute": "yes",
    "SystemCallArchitectures": "native",
    "PrivateNetwork": "yes",
    "IPAddressDeny": "any",
    "RemoveIPC": "yes",
    # Decided against, with the reason in the unit: see the comment above PrivateUsers=.
    "PrivateUsers": "no",
}


@pytest.mark.parametrize(("key", "value"), HARDENING.items())
def test_hardening(unit, key, value):
    assert one(unit, "Service", key) == value


def test_system_call_filter(unit):
    assert unit["Service"]["SystemCallFilter"] == [
        "@system-service",
        "~@privileged @resources",
        "setpriority",  # only so that the learning worker can make itself nicer than the loop
    ]


def test_no_private_devices_it_would_hide_the_adapter(unit):
    assert unit["Service"].get("PrivateDevices", ["no"]) == ["no"]


def test_udev_symlink_is_the_port_the_unit_opens():
    symlinks = set(re.findall(r'SYMLINK\+="([^"]+)"', RULES.read_text()))
    assert symlinks == {"wormd-rs485"}
    assert "--port /dev/wormd-rs485" in EXEC_START


def systemd_analyze() -> str:
    path = shutil.which("systemd-analyze")
    if path is None:
        pytest.skip("systemd-analyze is not installed (it comes with the systemd package)")
    return path


def runnable_copy(tmp_path: Path) -> Path:
    """The unit with ExecStart and ExecStopPost pointing at an executable that exists (verify
    checks every command's)."""
    true = shutil.which("true")
    assert true is not None
    text = UNIT.read_text()
    for key, binary in (("ExecStart", "wormd"), ("ExecStopPost", "wormd-safe-stop")):
        line = f"{key}=/opt/wormd/venv/bin/{binary} "
        assert text.count(line) == 1, line
        text = text.replace(line, f"{key}={true} ")
    copy = tmp_path / "wormd.service"
    copy.write_text(text)
    return copy


def test_systemd_analyze_verify_is_silent(tmp_path):
    analyze = systemd_analyze()
    copy = runnable_copy(tmp_path)
    done = subprocess.run(
        [analyze, "verify", "--man=no", str(copy)],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert (done.stdout + done.stderr).strip() == "", "verify warned:\n" + done.stderr


def test_verify_needs_the_exec_start_binary(tmp_path):
    """Why the verify test rewrites ExecStart: documents systemd-analyze's behaviour."""
    analyze = systemd_analyze()
    if Path("/opt/wormd/venv/bin/wormd").exists():
        pytest.skip("wormd is installed on this machine: verify would accept the unit as it is")
    copy = tmp_path / "wormd.service"
    shutil.copy(UNIT, copy)
    done = subprocess.run(
        [analyze, "verify", "--man=no", str(copy)],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert done.returncode != 0
    assert "/opt/wormd/venv/bin/wormd" in done.stderr
    assert "not executable" in done.stderr


def test_systemd_analyze_security_exposure(tmp_path):
    analyze = systemd_analyze()
    copy = runnable_copy(tmp_path)
    done = subprocess.run(
        [analyze, "security", "--offline=yes", "--no-pager", str(copy)],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    match = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", done.stdout)
    assert match, f"no exposure figure in:\n{done.stdout}\n{done.stderr}"
    exposure = float(match.group(1))
    assert exposure <= MAX_EXPOSURE, done.stdout
