"""wormctl against a ControlServer with a fake handler (in a background event loop).

Checks the requests each command sends, the exit status (0 / 1 / 2), --json, the one-line
errors, the status rendering with full and with missing fields, and watch --count.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import shutil
import socket
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog

from controller.daemon import paths
from controller.daemon.server import ControlServer
from controller.tools import statusview, wormctl
from wormcore.wire import CommandError, ErrorCode

COMMANDS = ("status", "walk", "stop", "estop", "arm", "relax", "gaits", "learn", "fault")

FULL_STATUS: dict[str, Any] = {
    "state": "walking",
    "segments": [
        {
            "index": k,
            "health": "failed" if k == 2 else "ok",
            "reason": "servo 9 does not reply" if k == 2 else None,
            "gripping": k % 2 == 0,
            "angle_deg": 20.0 * k,
            "servos": [
                {
                    "id": 4 * k + i + 1,
                    "ok": not (k == 2 and i == 0),
                    "position_deg": 10.0 * k,
                    "current_ma": 45,
                    "temperature_c": 31,
                    "voltage_v": 9.6,
                }
                for i in range(4)
            ],
        }
        for k in range(6)
    ],
    "working_segments": [0, 1, 3, 4, 5],
    "gait": {"name": "two_motion", "step": 3},
    "odometry_mm": 123.4,
    "sim": {"true_position_mm": 125.0},
    "loop": {"period_s": 0.02, "cycle_p50_ms": 1.25, "cycle_p99_ms": 3.5, "overruns": 2},
    "bus": {"tx_bytes": 1000, "rx_bytes": 2000, "timeouts": 3, "checksum_errors": 1, "retries": 4},
}


class FakeDaemon:
    """A ControlServer on its own event loop thread, recording what its handler is asked."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.calls: list[tuple[str, dict[str, Any]]] = []
        self.status: Any = FULL_STATUS
        self.loop = asyncio.new_event_loop()
        self.server = ControlServer(path, self.handle, COMMANDS, {"sim": True})
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.submit(self.server.start())

    def submit(self, coro: Any) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(10)

    async def handle(self, cmd: str, args: dict[str, Any]) -> Any:
        self.calls.append((cmd, args))
        if cmd == "status":
            return self.status
        if cmd == "walk" and args.get("gait") == "moonwalk":
            raise CommandError(
                ErrorCode.REFUSED, "no gait 'moonwalk'; known: two_motion, retrograde"
            )
        if cmd == "fault" and "servo" in args and args["servo"] > 24:
            raise CommandError(ErrorCode.BAD_ARGS, f"no servo {args['servo']}")
        if cmd == "gaits":
            return [{"name": "two_motion", "speed_mm_per_step": 21.0}, {"name": "retrograde"}]
        return {"accepted": cmd}

    def start_publishing(self, period_s: float = 0.005) -> None:
        async def publish() -> None:
            step = 0
            while True:
                self.server.publish(
                    {"state": "walking", "gait": {"name": "two_motion", "step": step}}
                    | {"odometry_mm": step * 2.5, "speed_mm_s": 4.0}
                )
                step += 1
                await asyncio.sleep(period_s)

        self.publisher = asyncio.run_coroutine_threadsafe(publish(), self.loop)

    def stop(self) -> None:
        if hasattr(self, "publisher"):
            self.publisher.cancel()
        self.submit(self.server.close())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()


@pytest.fixture
def short_dir() -> Iterator[Path]:
    directory = tempfile.mkdtemp(prefix="wormctl-", dir="/tmp")
    yield Path(directory)
    shutil.rmtree(directory, ignore_errors=True)


@pytest.fixture
def daemon(short_dir: Path) -> Iterator[FakeDaemon]:
    with structlog.testing.capture_logs():  # the daemon thread's logs stay out of capsys
        fake = FakeDaemon(short_dir / "w.sock")
        yield fake
        fake.stop()


def ctl(daemon: FakeDaemon, *argv: str) -> int:
    return wormctl.main(["--socket", str(daemon.path), *argv])


def one_error_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("wormctl")
    return lines[0]


# ---- requests ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "cmd", "args"),
    [
        (["status"], "status", {}),
        (["walk"], "walk", {}),
        (["walk", "two_motion"], "walk", {"gait": "two_motion"}),
        (["walk", "--steps", "12"], "walk", {"steps": 12}),
        (["walk", "retrograde", "--steps", "3"], "walk", {"gait": "retrograde", "steps": 3}),
        (["stop"], "stop", {}),
        (["estop"], "estop", {}),
        (["arm"], "arm", {}),
        (["relax"], "relax", {}),
        (["gaits"], "gaits", {}),
        (["learn"], "learn", {}),
        (["learn", "--budget-s", "2.5"], "learn", {"budget_s": 2.5}),
        (
            ["fault", "inject", "7", "dead"],
            "fault",
            {"action": "inject", "servo": 7, "kind": "dead"},
        ),
        (
            ["fault", "inject", "2", "broken_link", "--segment", "--duration-s", "4"],
            "fault",
            {"action": "inject", "segment": 2, "kind": "broken_link", "duration_s": 4.0},
        ),
        (
            ["fault", "inject", "5", "weak", "--param", "factor=0.5"],
            "fault",
            {"action": "inject", "servo": 5, "kind": "weak", "factor": 0.5},
        ),
        (
            ["fault", "inject", "line", "line_drop", "--param", "probability=0.01"],
            "fault",
            {"action": "inject", "kind": "line_drop", "probability": 0.01},
        ),
        (
            ["fault", "inject", "10", "stuck", "--at-step", "10", "--duration-s", "5"],
            "fault",
            {"action": "inject", "servo": 10, "kind": "stuck", "at_step": 10, "duration_s": 5.0},
        ),
        (["fault", "clear"], "fault", {"action": "clear"}),
        (["fault", "clear", "7"], "fault", {"action": "clear", "servo": 7}),
        (["fault", "clear", "3", "--segment"], "fault", {"action": "clear", "segment": 3}),
    ],
)
def test_each_command_sends_its_request(
    daemon: FakeDaemon, capsys: pytest.CaptureFixture[str], argv: list[str], cmd: str, args: Any
) -> None:
    assert ctl(daemon, *argv) == 0, capsys.readouterr().err
    assert daemon.calls == [(cmd, args)]


def test_watch_request_args() -> None:
    parser = wormctl.build_parser()
    assert wormctl.build_request(parser.parse_args(["watch"])) == ("watch", {})
    ns = parser.parse_args(["watch", "--hz", "2", "--count", "5"])
    assert wormctl.build_request(ns) == ("watch", {"hz": 2.0})


def test_options_may_follow_the_command(
    daemon: FakeDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    assert wormctl.main(["status", "--json", "--socket", str(daemon.path)]) == 0
    reply = json.loads(capsys.readouterr().out)
    assert reply["result"]["state"] == "walking"


def test_json_prints_the_whole_reply_as_one_line(
    daemon: FakeDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    assert ctl(daemon, "--json", "status") == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    reply = json.loads(out)
    assert reply == {"id": 1, "ok": True, "result": FULL_STATUS}

    assert ctl(daemon, "--json", "walk", "moonwalk") == 1
    captured = capsys.readouterr()
    assert captured.out.count("\n") == 1
    reply = json.loads(captured.out)
    assert reply["ok"] is False
    assert reply["error"]["code"] == ErrorCode.REFUSED
    assert "moonwalk" in one_error_line(captured.err)


def test_refused_is_exit_1_with_one_line(
    daemon: FakeDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    assert ctl(daemon, "walk", "moonwalk") == 1
    captured = capsys.readouterr()
    assert captured.out == ""
    assert one_error_line(captured.err) == (
        "wormctl: refused: no gait 'moonwalk'; known: two_motion, retrograde"
    )
    assert ctl(daemon, "fault", "inject", "99", "dead") == 1
    assert "bad_args: no servo 99" in one_error_line(capsys.readouterr().err)


def test_readable_results(daemon: FakeDaemon, capsys: pytest.CaptureFixture[str]) -> None:
    assert ctl(daemon, "stop") == 0
    assert capsys.readouterr().out == "accepted: stop\n"
    assert ctl(daemon, "gaits") == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split() == ["name", "speed_mm_per_step"]
    assert out[1].split() == ["two_motion", "21.0"]
    assert out[2].split() == ["retrograde", "-"]


# ---- unreachable -----------------------------------------------------------------------------

UNREACHABLE = re.compile(
    r"^wormctl: cannot reach wormd at (?P<path>\S+): (?P<why>.+) "
    r"\(is it running\? see `systemctl status wormd`\)$"
)


def test_no_socket_is_exit_2(short_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = short_dir / "absent.sock"
    assert wormctl.main(["--socket", str(path), "status"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    match = UNREACHABLE.match(one_error_line(captured.err))
    assert match is not None
    assert match["path"] == str(path)


def test_stale_socket_is_exit_2(short_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = short_dir / "stale.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()
    assert wormctl.main(["--socket", str(path), "--json", "status"]) == 2
    match = UNREACHABLE.match(one_error_line(capsys.readouterr().err))
    assert match is not None
    assert "refused" in match["why"]


def test_silent_daemon_is_a_timeout_exit_2(
    short_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = short_dir / "silent.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as silent:
        silent.bind(str(path))
        silent.listen(4)  # accepts into the backlog, never says hello
        assert wormctl.main(["--socket", str(path), "--timeout", "0.2", "status"]) == 2
    match = UNREACHABLE.match(one_error_line(capsys.readouterr().err))
    assert match is not None
    assert "no answer within 0.2 s" in match["why"]


def test_daemon_closing_the_connection_is_exit_2(
    short_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = short_dir / "rude.sock"

    async def serve_and_hang_up() -> int:
        async def hang_up(_r: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            writer.write(b'{"event": "hello", "version": 1}\n')
            await _r.readline()
            writer.close()

        server = await asyncio.start_unix_server(hang_up, path)
        try:
            return await asyncio.to_thread(wormctl.main, ["--socket", str(path), "status"])
        finally:
            server.close()
            await server.wait_closed()

    assert asyncio.run(serve_and_hang_up()) == 2
    match = UNREACHABLE.match(one_error_line(capsys.readouterr().err))
    assert match is not None
    assert "closed the connection" in match["why"]


def test_busy_daemon(daemon: FakeDaemon, capsys: pytest.CaptureFixture[str]) -> None:
    daemon.server.max_clients = 1

    async def hold_one() -> int:
        reader, writer = await asyncio.open_unix_connection(daemon.path)
        await reader.readline()
        try:
            return await asyncio.to_thread(ctl, daemon, "status")
        finally:
            writer.close()
            await writer.wait_closed()

    assert asyncio.run(hold_one()) == 1
    assert one_error_line(capsys.readouterr().err).startswith("wormctl: busy: ")


# ---- usage errors ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["fly"],
        ["walk", "--steps", "x"],
        ["walk", "--steps", "0"],
        ["learn", "--budget-s", "-1"],
        ["watch", "--hz", "0"],
        ["watch", "--count", "nan"],
        ["fault"],
        ["fault", "inject", "3"],
        ["fault", "inject", "three", "dead"],
        ["fault", "inject", "3", "weak", "--param", "factor"],
        ["fault", "inject", "3", "weak", "--param", "servo=4"],
        ["fault", "inject", "line", "line_drop", "--segment"],
        ["fault", "inject", "3", "dead", "--at-step", "-1"],
        ["fault", "clear", "--segment"],
        ["status", "--timeout", "0"],
        ["status", "extra"],
    ],
)
def test_bad_arguments_are_one_line_and_exit_2(
    daemon: FakeDaemon, capsys: pytest.CaptureFixture[str], argv: list[str]
) -> None:
    assert ctl(daemon, *argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    one_error_line(captured.err)
    assert daemon.calls == []


# ---- status rendering ------------------------------------------------------------------------


def test_status_is_rendered_readably(
    daemon: FakeDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    assert ctl(daemon, "status") == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].split() == ["segment", "health", "gripping", "angle_deg", "reason"]
    assert lines[1].split() == ["0", "ok", "yes", "0.0", "-"]
    assert lines[3].split()[:4] == ["2", "failed", "yes", "40.0"]
    assert "servo 9 does not reply" in lines[3]
    servo_header = lines.index(next(line for line in lines if line.startswith("servo ")))
    assert lines[servo_header].split() == [
        "servo",
        "segment",
        "position_deg",
        "current_ma",
        "temperature_c",
        "voltage_v",
        "ok",
    ]
    servo_9 = next(line.split() for line in lines if line.startswith("9 "))
    assert servo_9 == ["9", "2", "20.0", "45", "31", "9.60", "no"]
    assert sum(1 for line in lines if re.match(r"^\d+\s+\d+\s", line)) == 24
    assert "state: walking" in out
    assert "working segments: 0 1 3 4 5" in out
    assert "gait: two_motion, step 3" in out
    assert "odometry: 123.4 mm" in out
    assert "sim true position: 125.0 mm" in out
    assert "period_ms 20.0" in out
    assert "cycle_p50_ms 1.25" in out
    assert "cycle_p99_ms 3.50" in out
    assert "overruns 2" in out
    assert "tx_bytes 1000, rx_bytes 2000, timeouts 3, checksum_errors 1, retries 4" in out


@pytest.mark.parametrize(
    "status",
    [
        {},
        None,
        [],
        "weird",
        {"state": None, "segments": None, "gait": None, "sim": None, "loop": None, "bus": None},
        {"segments": [{"index": 0}, {"servos": [{}]}, None, 5, {"servos": None}]},
        {"segments": [{"index": 0, "servos": [{"id": 1, "position_deg": None, "ok": None}]}]},
        {"segments": "many", "working_segments": None, "gait": "x", "loop": [], "bus": 5},
        {"gait": {"name": None}, "sim": {"true_position_mm": None}, "odometry_mm": "?"},
        {"loop": {"period_s": None, "jitter_ms": 0.5}, "bus": {"extra": 1}, "uptime_s": 5},
        {"working_segments": [], "mode": {"nested": True}, "odometry_mm": float("nan")},
    ],
)
def test_status_rendering_tolerates_missing_and_unexpected_fields(status: Any) -> None:
    text = statusview.format_status(status)
    assert "state: " in text


def test_status_with_fields_missing_over_the_socket(
    daemon: FakeDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    daemon.status = {"state": "immobile", "segments": [{"index": 0, "health": None}], "x": 1}
    assert ctl(daemon, "status") == 0
    out = capsys.readouterr().out
    assert "state: immobile" in out
    assert "gait: -" in out
    assert "x: 1" in out


# ---- watch -----------------------------------------------------------------------------------


def test_watch_count_prints_that_many_lines(
    daemon: FakeDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    daemon.start_publishing()
    assert ctl(daemon, "watch", "--count", "3") == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3
    steps = [int(re.search(r"step (\d+)", line).group(1)) for line in lines]  # type: ignore[union-attr]
    assert steps == list(range(steps[0], steps[0] + 3))
    assert all("walking" in line and "mm" in line and "mm/s" in line for line in lines)


def test_watch_json_prints_the_raw_events(
    daemon: FakeDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    daemon.start_publishing()
    assert ctl(daemon, "watch", "--count", "2", "--json", "--hz", "100") == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2
    assert all(json.loads(line)["event"] == "telemetry" for line in lines)


def test_watch_ctrl_c_is_exit_0(
    daemon: FakeDaemon, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    def interrupted(coro: Any) -> Any:
        coro.close()
        raise KeyboardInterrupt

    monkeypatch.setattr(asyncio, "run", interrupted)
    assert ctl(daemon, "watch") == 0
    assert capsys.readouterr().err == ""


def test_format_event_tolerates_anything() -> None:
    assert "walking" in statusview.format_event({"event": "telemetry", "state": "walking"})
    assert statusview.format_event({"event": "fault", "servo": 3}) == 'fault: {"servo":3}'
    line = statusview.format_event({"step": 4, "gait": None, "sim": {"true_position_mm": 1.0}})
    assert "step 4" in line
    assert "sim 1.0 mm" in line
    statusview.format_event({"gait": 5, "odometry_mm": None, "speed_mm_per_step": "x"})


# ---- the reusable client ---------------------------------------------------------------------


def test_request_sync_and_connection(daemon: FakeDaemon) -> None:
    reply = wormctl.request_sync(daemon.path, "walk", {"gait": "two_motion"})
    assert reply == {"id": 1, "ok": True, "result": {"accepted": "walk"}}

    async def session() -> None:
        async with await wormctl.Connection.open(daemon.path) as connection:
            assert connection.hello["sim"] is True
            first = await connection.call("status")
            second = await connection.call("stop")
            assert (first["id"], second["id"]) == (1, 2)

    asyncio.run(session())
    with pytest.raises(wormctl.UnreachableError, match="no socket there"):
        wormctl.request_sync(daemon.path.with_name("nothing.sock"), "status")


def test_client_finds_the_socket(short_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(paths, "SYSTEM_SOCKET_PATH", short_dir / "system" / "wormd.sock")
    env = {"WORMD_SOCKET": "/x.sock", "RUNTIME_DIRECTORY": str(short_dir)}
    assert paths.client_socket_path(env) == Path("/x.sock")
    del env["WORMD_SOCKET"]
    # nothing exists: the daemon's default, so the error names where a daemon would be
    assert paths.client_socket_path(env) == short_dir / "wormd.sock"
    runtime = short_dir / "user"
    (runtime / "wormd").mkdir(parents=True)
    (runtime / "wormd" / "wormd.sock").touch()
    env = {"XDG_RUNTIME_DIR": str(runtime)}
    assert paths.client_socket_path(env) == runtime / "wormd" / "wormd.sock"


def test_wormd_socket_env_is_the_clients_default(
    daemon: FakeDaemon, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WORMD_SOCKET", str(daemon.path))
    assert wormctl.main(["stop"]) == 0
    assert daemon.calls == [("stop", {})]
    assert os.environ["WORMD_SOCKET"] == str(daemon.path)


def test_health_clear_builds_its_request():
    parser = wormctl.build_parser()
    assert wormctl.build_request(parser.parse_args(["health", "clear"])) == (
        "health",
        {"action": "clear"},
    )
    assert wormctl.build_request(parser.parse_args(["health", "clear", "2"])) == (
        "health",
        {"action": "clear", "segment": 2},
    )


def test_status_shows_failures_learning_and_resumes():
    text = statusview.format_status(
        {
            "state": "relearning",
            "reason": "learning a gait over segments 0, 1, 3, 4, 5",
            "failures": [
                {
                    "segment": 2,
                    "servos": [9],
                    "cycle": 38,
                    "step": 4,
                    "reason": "servo 9: no reply for 3 cycles",
                }
            ],
            "learning": {
                "state": "done",
                "working_segments": [0, 1, 3, 4, 5],
                "elapsed_s": 4.2,
                "budget_s": 60,
                "gait": "learned-01345",
                "mm_per_step": 29.8,
                "source": "learned",
            },
            "resumes": [
                {
                    "gait": "learned-01345",
                    "kept": "reference",
                    "reference": "two-motion",
                    "learned_mm_per_step": 26.1,
                    "kept_mm_per_step": 29.53,
                    "cycle": 160,
                },
                {"gait": "learned-01345", "kept": "stored", "cycle": 400},
            ],
        }
    )
    assert "because: learning a gait over segments 0, 1, 3, 4, 5" in text
    assert "failed: segment 2 (servos 9) at cycle 38, step 4: servo 9: no reply" in text
    assert "learned-01345, 29.8 mm/step" in text
    assert (
        "walked on: learned-01345 (reference two-motion) at cycle 160; the learner's own gait "
        "26.1 mm/step, kept 29.5 (model)"
    ) in text
    assert "walked on: learned-01345 (stored) at cycle 400\n" in text + "\n"


def test_status_shows_the_commissioning_job_the_profile_and_the_line_check() -> None:
    status = {
        "state": "commissioning",
        "commissioning": {
            "job": {"name": "scan", "fraction": 0.4, "message": "ID 53", "elapsed_s": 1.2},
            "profile": "/x/profile.yaml",
        },
        "profile": {
            "path": "/x/profile.yaml",
            "created_at": "2026-12-18T18:00:00Z",
            "zero_calibrated": True,
            "press_calibrated": False,
            "problem": "the profile has no press calibration: run `wormctl calibrate press`",
        },
        "line": {"diagnosis": "nothing comes back", "echo_found": True, "echo_configured": False},
    }
    lines = statusview.format_status(status).splitlines()
    assert "commissioning: scan 40 %: ID 53 (1.2 s)" in lines
    assert "profile: /x/profile.yaml, written 2026-12-18T18:00:00Z (calibrated: zero)" in lines
    assert "profile: the profile has no press calibration: run `wormctl calibrate press`" in lines
    assert "line: nothing comes back" in lines
    assert "line: the adapter echoes (bus.echo is false): set bus.echo: true" in lines
    assert not [line for line in lines if line.startswith(("profile: {", "line: {"))]
