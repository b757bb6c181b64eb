"""wormctl's commissioning commands against a fake daemon (a ControlServer in a background loop).

Checks the exact requests, the usage errors (nothing sent), the outputs (the daemon's text,
commission's detail, the profile's age), --json, refusals, the confirmation prompts with and
without a terminal and with --yes, the progress shown from the polled status (on a terminal and
not), Ctrl-C while a job runs, and a daemon that stops answering status.
"""

from __future__ import annotations

import asyncio
import io
import json
import os
import shutil
import signal
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog

from controller.daemon import commissioning
from controller.daemon.server import ControlServer
from controller.tools import commission_cli, wormctl
from tests.controller.tools.test_wormctl import one_error_line
from wormcore.wire import CommandError, ErrorCode

ENTER_DETAIL = "commissioning: no gait runs; `wormctl commission --done` to leave"
SCAN_TEXT = "baud 115200: 24 servos answer\nid  model   firmware\n 1  0x4051  3\n 2  0x4051  3"
PROFILE_TEXT = "profile version 1, written 2024-05-01T10:00:00Z (3 h ago)\nservo  sign\n    1    +1"
SELFTEST_TEXT = "segment  contract  expand  grip  release\n      0  ok        ok      ok    ok"
RESULTS: dict[str, Any] = {
    "commission": {"state": "commissioning", "detail": ENTER_DETAIL},
    "scan": {"servos": [{"servo_id": 1}, {"servo_id": 2}], "missing": [], "text": SCAN_TEXT},
    "servo": {"servo_id": 5, "register": "max_torque", "value": 100, "unit": "%"},
    "baud": {"old_baud": 115200, "new_baud": 460800, "text": "servos 1-24 moved to 460800 baud"},
    "calibrate": {"offsets_deg": {"1": 1.5}, "text": "servo  offset deg  sign\n    1  1.50  +1"},
    "selftest": {"passed": True, "text": SELFTEST_TEXT},
    "profile": {
        "path": "/var/lib/wormd/profile.yaml",
        "profile": {"version": 1},
        "age_s": 3 * 3600 + 100.0,
        "text": PROFILE_TEXT,
    },
}


def job(fraction: float, message: str, elapsed_s: float, name: str = "scan") -> dict[str, Any]:
    return {"name": name, "fraction": fraction, "message": message, "elapsed_s": elapsed_s}


JOBS = [
    job(0.1, "pinging ID 13 at 115200 baud", 0.5),
    job(0.5, "pinging ID 64 at 115200 baud", 1.0),
    job(1.0, "reading ROM of 24 servos", 1.5),
]


class CommissioningDaemon:
    """A ControlServer answering the commissioning commands, on its own event loop thread.

    ``jobs``: status's ``commissioning.job`` at each poll (None after the last); the job
    commands answer once status has been polled ``answer_after_polls`` times, or never
    (``hang``); ``on_job`` is called (in the daemon's thread) when one arrives.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.calls: list[tuple[str, dict[str, Any]]] = []
        self.results: dict[str, Any] = dict(RESULTS)
        self.jobs: list[dict[str, Any]] = []
        self.polls = 0
        self.answer_after_polls = 0
        self.hang = False
        self.status_hangs = False
        self.on_job: Callable[[], None] | None = None
        self.loop = asyncio.new_event_loop()
        commands = (*commissioning.COMMISSIONING_COMMANDS, "status", "estop")
        self.server = ControlServer(path, self.handle, commands, {"sim": True})
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.polled = self.submit(self._condition())
        self.submit(self.server.start())

    @staticmethod
    async def _condition() -> asyncio.Condition:
        return asyncio.Condition()

    def submit(self, coro: Any) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(10)

    async def handle(self, cmd: str, args: dict[str, Any]) -> Any:
        if cmd == "status":
            if self.status_hangs:
                await asyncio.Event().wait()
            current = self.jobs[self.polls] if self.polls < len(self.jobs) else None
            async with self.polled:
                self.polls += 1
                self.polled.notify_all()
            return {"state": "commissioning", "commissioning": {"job": current, "profile": "-"}}
        self.calls.append((cmd, args))
        if cmd in commission_cli.JOBS:
            if self.on_job is not None:
                self.on_job()
            if self.hang:
                await asyncio.Event().wait()
            async with self.polled:
                await self.polled.wait_for(lambda: self.polls >= self.answer_after_polls)
        result = self.results[cmd]
        if isinstance(result, Exception):
            raise result
        return result

    def stop(self) -> None:
        self.submit(self.server.close())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()


@pytest.fixture
def daemon() -> Iterator[CommissioningDaemon]:
    directory = Path(tempfile.mkdtemp(prefix="wormctl-", dir="/tmp"))
    with structlog.testing.capture_logs():
        fake = CommissioningDaemon(directory / "w.sock")
        yield fake
        fake.stop()
    shutil.rmtree(directory, ignore_errors=True)


@pytest.fixture(autouse=True)
def fast_polls(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(commission_cli, "POLL_S", 0.01)


def terminals(
    monkeypatch: pytest.MonkeyPatch,
    *,
    stdin: bool = False,
    stdout: bool = False,
    stderr: bool = False,
    answer: str = "",
) -> None:
    """Fake which of the standard streams are terminals; stdin reads ``answer``."""
    monkeypatch.setattr(sys, "stdin", io.StringIO(answer))

    def is_terminal(stream: Any) -> bool:
        return {id(sys.stdin): stdin, id(sys.stdout): stdout, id(sys.stderr): stderr}.get(
            id(stream), False
        )

    monkeypatch.setattr(commission_cli, "_is_terminal", is_terminal)


@pytest.fixture(autouse=True)
def no_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    terminals(monkeypatch)


def ctl(daemon: CommissioningDaemon, *argv: str) -> int:
    return wormctl.main(["--socket", str(daemon.path), *argv])


# ---- requests ------------------------------------------------------------------------------

REQUESTS = [
    (["commission"], "commission", {"action": "enter"}),
    (["commission", "--done"], "commission", {"action": "done"}),
    (["scan"], "scan", {}),
    (["scan", "--baud", "460800"], "scan", {"baud": 460800}),
    (["scan", "--all-bauds"], "scan", {"all_bauds": True}),
    (
        ["servo", "5", "get", "max_torque"],
        "servo",
        {"id": 5, "action": "get", "register": "max_torque"},
    ),
    (
        ["servo", "5", "set", "max_torque", "50"],
        "servo",
        {"id": 5, "action": "set", "register": "max_torque", "value": 50},
    ),
    (
        ["servo", "127", "set", "cw_angle_limit", "-135.5", "--flash"],
        "servo",
        {"id": 127, "action": "set", "register": "cw_angle_limit", "value": -135.5, "flash": True},
    ),
    (["servo", "1", "set-id", "25"], "servo", {"id": 1, "action": "set-id", "new": 25}),
    (["baud", "460800"], "baud", {"baud": 460800}),
    (["calibrate", "zero"], "calibrate", {"what": "zero"}),
    (["calibrate", "press"], "calibrate", {"what": "press"}),
    (["selftest"], "selftest", {}),
    (["profile"], "profile", {}),
]


@pytest.mark.parametrize(("argv", "cmd", "args"), REQUESTS)
def test_each_command_sends_its_request_and_exits_0(
    daemon: CommissioningDaemon,
    capsys: pytest.CaptureFixture[str],
    argv: list[str],
    cmd: str,
    args: dict[str, Any],
) -> None:
    assert ctl(daemon, *argv) == 0, capsys.readouterr().err
    assert daemon.calls == [(cmd, args)]
    sent = json.dumps(args, sort_keys=True)
    assert json.dumps(daemon.calls[0][1], sort_keys=True) == sent  # types too: 50 stays an int
    assert capsys.readouterr().err == ""


def test_the_vocabulary_is_the_daemons() -> None:
    assert set(commissioning.COMMISSIONING_COMMANDS) == commission_cli.COMMANDS
    assert commissioning.NEEDS_COMMISSIONING == commission_cli.JOBS
    assert commission_cli.CALIBRATIONS == commissioning.CALIBRATIONS
    parser = wormctl.build_parser()
    actions = {
        wormctl.build_request(parser.parse_args(["servo", "3", *rest]))[1]["action"]
        for rest in (["get", "reverse"], ["set", "reverse", "1"], ["set-id", "4"])
    }
    assert actions == set(commissioning.SERVO_ACTIONS)
    actions = {
        wormctl.build_request(parser.parse_args(["commission", *rest]))[1]["action"]
        for rest in ([], ["--done"])
    }
    assert actions == set(commissioning.COMMISSION_ACTIONS)


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["servo", "0", "get", "max_torque"], "expected a servo ID 1..127, got 0"),
        (["servo", "128", "get", "max_torque"], "expected a servo ID 1..127, got 128"),
        (["servo", "five", "get", "max_torque"], "expected a servo ID 1..127, got 'five'"),
        (["servo", "5", "get", "maxtorque"], "did you mean 'max_torque'? known: model_number,"),
        (["servo", "5", "get", "volume"], "unknown register 'volume': known: model_number,"),
        (["servo", "5", "set", "present_position", "3"], "present_position is read-only"),
        (["servo", "5", "set", "max_torque", "300"], "does not fit the register"),
        (["servo", "5", "set", "max_torque", "nan"], "expected a finite number"),
        (["servo", "5", "set", "max_torque", "lots"], "expected a number, got 'lots'"),
        (["servo", "5", "set", "max_torque", "50", "--flash"], "RAM register (0x23)"),
        (["servo", "5", "set", "max_torque"], "required"),
        (["servo", "5", "set-id", "5"], "servo 5 has ID 5 already"),
        (["servo", "5", "set-id", "200"], "expected a servo ID 1..127, got 200"),
        (["servo", "5", "ping"], "invalid choice"),
        (["servo", "5"], "required"),
        (["scan", "--baud", "100000"], "one of 9600, 14400, 19200"),
        (["scan", "--baud", "115200", "--all-bauds"], "not allowed with"),
        (["baud", "fast"], "expected a baud rate, one of 9600"),
        (["baud"], "required"),
        (["calibrate", "sideways"], "invalid choice: 'sideways'"),
        (["calibrate"], "required"),
        (["commission", "--leave"], "unrecognized arguments"),
        (["profile", "extra"], "unrecognized arguments"),
    ],
)
def test_usage_errors_are_one_line_exit_2_and_send_nothing(
    daemon: CommissioningDaemon, capsys: pytest.CaptureFixture[str], argv: list[str], says: str
) -> None:
    assert ctl(daemon, *argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert says in one_error_line(captured.err)
    assert daemon.calls == []
    assert daemon.polls == 0


def test_the_register_and_baud_errors_list_the_choices(
    daemon: CommissioningDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    assert ctl(daemon, "servo", "5", "get", "volume") == 2
    err = capsys.readouterr().err
    assert all(name in err for name in ("servo_id", "max_torque", "present_voltage"))
    assert ctl(daemon, "servo", "5", "set", "model_number", "1") == 2
    err = capsys.readouterr().err
    assert "writable: servo_id, reverse" in err and "torque_enable" in err
    assert ctl(daemon, "baud", "1") == 2
    assert "9600, 14400, 19200, 28800, 38400, 57600, 76800, 115200, 153600, 230400, 460800" in (
        capsys.readouterr().err
    )


# ---- outputs -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "out"),
    [
        (["commission"], ENTER_DETAIL),
        (["scan"], SCAN_TEXT),
        (["baud", "460800"], "servos 1-24 moved to 460800 baud"),
        (["selftest"], SELFTEST_TEXT),
        (
            ["profile"],
            f"{PROFILE_TEXT}\nthe profile is /var/lib/wormd/profile.yaml",
        ),
        # no text: key: value lines, as wormctl prints any result
        (
            ["servo", "5", "get", "max_torque"],
            "servo_id: 5\nregister: max_torque\nvalue: 100\nunit: %",
        ),
    ],
)
def test_prints_the_daemons_text(
    daemon: CommissioningDaemon, capsys: pytest.CaptureFixture[str], argv: list[str], out: str
) -> None:
    assert ctl(daemon, *argv) == 0
    captured = capsys.readouterr()
    assert captured.out == out + "\n"
    assert captured.err == ""


def test_commission_detail_is_one_line(
    daemon: CommissioningDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    daemon.results["commission"] = {"state": "idle", "detail": "servos taken\nover again"}
    assert ctl(daemon, "commission", "--done") == 0
    assert capsys.readouterr().out == "servos taken over again\n"


@pytest.mark.parametrize(
    ("age_s", "words"),
    [(0.4, "0 s"), (59, "59 s"), (600, "10 min"), (3 * 3600, "3 h"), (9 * 86400, "9 days")],
)
def test_profile_age_in_words(age_s: float, words: str) -> None:
    assert commission_cli.age_words(age_s) == words


def test_a_failed_selftest_prints_its_table_and_exits_1(
    daemon: CommissioningDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    daemon.results["selftest"] = {"passed": False, "text": "segment 2: FAIL (no grip felt)"}
    assert ctl(daemon, "selftest") == 1
    captured = capsys.readouterr()
    assert captured.out == "segment 2: FAIL (no grip felt)\n"
    assert "self-test failed" in one_error_line(captured.err)


@pytest.mark.parametrize(("argv", "cmd", "args"), REQUESTS)
def test_json_prints_the_whole_reply_as_one_line(
    daemon: CommissioningDaemon,
    capsys: pytest.CaptureFixture[str],
    argv: list[str],
    cmd: str,
    args: dict[str, Any],
) -> None:
    daemon.jobs = JOBS  # progress to show, but not with --json
    daemon.answer_after_polls = len(JOBS) if cmd in commission_cli.JOBS else 0
    assert ctl(daemon, *argv, "--json") == 0
    captured = capsys.readouterr()
    assert captured.out.count("\n") == 1
    assert json.loads(captured.out) == {"id": 1, "ok": True, "result": RESULTS[cmd]}
    assert captured.err == ""
    assert daemon.calls == [(cmd, args)]


@pytest.mark.parametrize("as_json", [False, True])
@pytest.mark.parametrize(
    ("argv", "cmd"),
    [(["calibrate", "press"], "calibrate"), (["profile"], "profile"), (["scan"], "scan")],
)
def test_a_refusal_is_the_daemons_message_on_one_line_and_exit_1(
    daemon: CommissioningDaemon,
    capsys: pytest.CaptureFixture[str],
    argv: list[str],
    cmd: str,
    as_json: bool,
) -> None:
    message = f"{cmd} needs the commissioning state (no gait runs): `wormctl commission` first"
    daemon.results[cmd] = CommandError(ErrorCode.REFUSED, message)
    assert ctl(daemon, *argv, *(["--json"] if as_json else [])) == 1
    captured = capsys.readouterr()
    assert one_error_line(captured.err) == f"wormctl: refused: {message}"
    if as_json:
        assert json.loads(captured.out)["error"] == {"code": "refused", "message": message}
    else:
        assert captured.out == ""


@pytest.mark.parametrize("argv", [["scan"], ["profile"], ["commission"]])
def test_no_daemon_is_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str]
) -> None:
    assert wormctl.main(["--socket", str(tmp_path / "none.sock"), *argv]) == 2
    assert "cannot reach wormd" in one_error_line(capsys.readouterr().err)


# ---- confirmation --------------------------------------------------------------------------

PROMPTED = [
    (["calibrate", "zero"], "hold (or jig) every segment's links straight"),
    (["calibrate", "press"], "place the robot in the pipe"),
    (["selftest"], "place the robot in the pipe"),
    (["baud", "460800"], "ROM will be rewritten: every servo moves to 460800 baud"),
    (["servo", "3", "set-id", "9"], "ROM will be rewritten: servo 3 gets ID 9"),
    (["servo", "3", "set", "reverse", "1", "--flash"], "ROM will be rewritten: servo 3's reverse"),
]


@pytest.mark.parametrize(("argv", "says"), PROMPTED)
def test_on_a_terminal_it_asks_first_and_yes_sends(
    daemon: CommissioningDaemon,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    argv: list[str],
    says: str,
) -> None:
    terminals(monkeypatch, stdin=True, stdout=True, answer="y\n")
    assert ctl(daemon, *argv) == 0
    out = capsys.readouterr().out
    assert says in out and "Go on? [y/N] " in out
    if argv == ["calibrate", "zero"]:  # limp first, then the question, then the measurement
        assert daemon.calls == [
            ("calibrate", {"what": "zero", "stage": "limp"}),
            ("calibrate", {"what": "zero"}),
        ]
    else:
        assert len(daemon.calls) == 1


@pytest.mark.parametrize("answer", ["n\n", "\n", "", "maybe\n"])
@pytest.mark.parametrize(("argv", "says"), PROMPTED)
def test_anything_but_yes_exits_1_having_sent_nothing(
    daemon: CommissioningDaemon,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    argv: list[str],
    says: str,
    answer: str,
) -> None:
    terminals(monkeypatch, stdin=True, stdout=True, answer=answer)
    assert ctl(daemon, *argv) == 1
    captured = capsys.readouterr()
    assert says in captured.out
    if argv == ["calibrate", "zero"]:  # the servos went limp before the question; no more
        assert "not confirmed; nothing was measured" in one_error_line(captured.err)
        assert daemon.calls == [("calibrate", {"what": "zero", "stage": "limp"})]
    else:
        assert "not confirmed; nothing was sent" in one_error_line(captured.err)
        assert daemon.calls == []
    assert daemon.polls == 0


@pytest.mark.parametrize(
    "where",
    [
        {"stdin": True, "stdout": True, "yes": True},  # --yes
        {"stdin": False, "stdout": True, "yes": False},  # a script feeds stdin
        {"stdin": True, "stdout": False, "yes": False},  # output to a pipe
    ],
)
@pytest.mark.parametrize(("argv", "says"), PROMPTED)
def test_no_question_with_yes_or_without_a_terminal(
    daemon: CommissioningDaemon,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    argv: list[str],
    says: str,
    where: dict[str, bool],
) -> None:
    terminals(monkeypatch, stdin=where["stdin"], stdout=where["stdout"], answer="n\n")
    assert ctl(daemon, *argv, *(["--yes"] if where["yes"] else [])) == 0
    out = capsys.readouterr().out
    assert says not in out and "[y/N]" not in out
    assert len(daemon.calls) == 1


@pytest.mark.parametrize(
    "argv",
    [
        ["scan"],
        ["servo", "3", "get", "reverse"],
        ["servo", "3", "set", "reverse", "1"],  # not flashed: gone at the next reboot
        ["commission"],
        ["commission", "--done"],
        ["profile"],
    ],
)
def test_the_others_never_ask(
    daemon: CommissioningDaemon,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    argv: list[str],
) -> None:
    terminals(monkeypatch, stdin=True, stdout=True, answer="n\n")
    assert ctl(daemon, *argv) == 0
    assert "[y/N]" not in capsys.readouterr().out
    assert len(daemon.calls) == 1


# ---- progress ------------------------------------------------------------------------------

LINES = [
    "scan 10 %: pinging ID 13 at 115200 baud (0.5 s)",
    "scan 50 %: pinging ID 64 at 115200 baud (1.0 s)",
    "scan 100 %: reading ROM of 24 servos (1.5 s)",
]


def test_progress_lines_from_the_polled_status_when_stderr_is_not_a_terminal(
    daemon: CommissioningDaemon, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(commission_cli, "LINE_EVERY_S", 0.0)
    daemon.jobs, daemon.answer_after_polls = JOBS, len(JOBS)
    assert ctl(daemon, "scan") == 0
    captured = capsys.readouterr()
    assert captured.err.splitlines() == LINES
    assert captured.out == SCAN_TEXT + "\n"
    assert daemon.polls >= len(JOBS)


def test_progress_lines_are_spaced_out(
    daemon: CommissioningDaemon, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(commission_cli, "LINE_EVERY_S", 3600.0)
    daemon.jobs, daemon.answer_after_polls = JOBS, len(JOBS)
    assert ctl(daemon, "scan") == 0
    assert capsys.readouterr().err.splitlines() == LINES[:1]


def test_progress_on_a_terminal_is_one_line_rewritten_then_cleared(
    daemon: CommissioningDaemon, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    terminals(monkeypatch, stderr=True)
    daemon.jobs, daemon.answer_after_polls = JOBS, len(JOBS)
    assert ctl(daemon, "scan") == 0
    err = capsys.readouterr().err
    assert "\n" not in err
    shown = [LINES[0], LINES[1], LINES[2].ljust(len(LINES[1]))]
    assert err == "".join("\r" + line for line in shown) + "\r" + " " * len(LINES[2]) + "\r"


def test_progress_fields_may_be_missing() -> None:
    assert commission_cli.format_job({}) == "job: under way"
    assert commission_cli.format_job({"name": "baud", "fraction": 0.25, "message": "a\nb"}) == (
        "baud 25 %: a b"
    )


def test_ctrl_c_leaves_the_job_to_the_daemon_and_exits_130(
    daemon: CommissioningDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    daemon.hang = True
    daemon.on_job = lambda: os.kill(os.getpid(), signal.SIGINT)
    assert ctl(daemon, "calibrate", "press") == 130
    captured = capsys.readouterr()
    line = one_error_line(captured.err)
    assert "calibrate press goes on in the daemon" in line and "`wormctl estop` stops it" in line
    assert captured.out == ""
    assert daemon.calls == [("calibrate", {"what": "press"})]


def test_a_daemon_that_stops_answering_status_is_exit_2(
    daemon: CommissioningDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    daemon.hang = daemon.status_hangs = True
    assert ctl(daemon, "--timeout", "0.2", "selftest") == 2
    line = one_error_line(capsys.readouterr().err)
    assert "no answer to status within 0.2 s while selftest was under way" in line


def test_a_job_outlasts_the_timeout_while_status_answers(
    daemon: CommissioningDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    daemon.answer_after_polls = 30  # 0.3 s of polls at least, with a 0.1 s timeout
    assert ctl(daemon, "--timeout", "0.1", "baud", "460800") == 0
    assert capsys.readouterr().out == "servos 1-24 moved to 460800 baud\n"
