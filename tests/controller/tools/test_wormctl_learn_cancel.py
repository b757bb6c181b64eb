"""``wormctl learn cancel``: the request it sends, its one line, its refusal; and the line
``wormctl status`` prints when status left older log entries out."""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog

from controller.tools import statusview, wormctl
from tests.controller.tools.test_wormctl import FULL_STATUS, FakeDaemon, one_error_line
from wormcore.wire import CommandError, ErrorCode

DETAIL = (
    "cancelled the relearning run over segments 0 1 3 4 5 after 2.5 s (1200 of 3000 trials); "
    "its worker is stopped, nothing was kept; state holding (walk learns a gait again)"
)
CANCELLED = {
    "cancelled": "relearning",
    "state": "holding",
    "reason": "relearning cancelled by the learn cancel command",
    "learning": {"state": "cancelled", "relearning": True},
    "detail": DETAIL,
}


class CancellingDaemon(FakeDaemon):
    """Answers ``learn cancel`` once, then has nothing to cancel."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.running = True

    async def handle(self, cmd: str, args: dict[str, Any]) -> Any:
        if cmd == "learn" and args.get("action") == "cancel":
            self.calls.append((cmd, args))
            if not self.running:
                raise CommandError(ErrorCode.REFUSED, "no learning run to cancel: none is running")
            self.running = False
            return CANCELLED
        return await super().handle(cmd, args)


@pytest.fixture
def daemon() -> Iterator[CancellingDaemon]:
    directory = Path(tempfile.mkdtemp(prefix="wormctl-", dir="/tmp"))
    with structlog.testing.capture_logs():
        fake = CancellingDaemon(directory / "w.sock")
        yield fake
        fake.stop()
    shutil.rmtree(directory, ignore_errors=True)


def ctl(daemon: FakeDaemon, *argv: str) -> int:
    return wormctl.main(["--socket", str(daemon.path), *argv])


@pytest.mark.parametrize(
    ("argv", "sent"),
    [
        (["learn"], ("learn", {})),
        (["learn", "--budget-s", "2.5"], ("learn", {"budget_s": 2.5})),
        (["learn", "cancel"], ("learn", {"action": "cancel"})),
        (["learn", "--json", "cancel"], ("learn", {"action": "cancel"})),
    ],
)
def test_learn_and_learn_cancel_build_their_requests(argv: list[str], sent: Any) -> None:
    ns = wormctl.build_parser().parse_args(argv)
    assert wormctl.build_request(ns) == sent


def test_learn_cancel_prints_one_line_then_a_second_is_refused(
    daemon: CancellingDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    assert ctl(daemon, "learn", "cancel") == 0
    captured = capsys.readouterr()
    assert captured.out == DETAIL + "\n" and captured.err == ""
    assert ctl(daemon, "learn", "cancel") == 1
    captured = capsys.readouterr()
    assert captured.out == ""
    assert one_error_line(captured.err) == (
        "wormctl: refused: no learning run to cancel: none is running"
    )
    assert daemon.calls == [("learn", {"action": "cancel"})] * 2


def test_learn_cancel_json_is_the_whole_reply(
    daemon: CancellingDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    assert ctl(daemon, "learn", "cancel", "--json") == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and json.loads(out)["result"] == CANCELLED


def test_format_cancelled_without_a_detail_is_still_one_line() -> None:
    assert wormctl.format_cancelled({"cancelled": "learn", "state": "idle"}) == (
        "cancelled: learn; state idle"
    )
    assert wormctl.format_cancelled({"detail": "two\nlines"}) == "two lines"
    assert wormctl.format_cancelled(None) == "cancelled: -; state -"


@pytest.mark.parametrize(
    "argv",
    [["learn", "cancel", "--budget-s", "3"], ["learn", "stop"], ["learn", "cancel", "now"]],
)
def test_bad_learn_cancel_lines_are_one_line_and_exit_2(
    daemon: CancellingDaemon, capsys: pytest.CaptureFixture[str], argv: list[str]
) -> None:
    assert ctl(daemon, *argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    one_error_line(captured.err)
    assert daemon.calls == []


def test_status_says_what_it_left_out_and_hides_the_counts() -> None:
    status = FULL_STATUS | {
        "failures": [],
        "failures_total": 0,
        "failures_dropped": 0,
        "resumes": [],
        "resumes_total": 25,
        "resumes_dropped": 5,
        "step_faults": [],
        "step_faults_total": 3,
        "step_faults_dropped": 0,
    }
    text = statusview.format_status(status)
    assert "older entries left out of status (the newest are shown): resumes 5 of 25" in text
    assert "_total" not in text and "_dropped" not in text
    assert "left out" not in statusview.format_status(FULL_STATUS)
    # a daemon's odd counts are no reason to fail
    odd = FULL_STATUS | {"failures_dropped": "many", "resumes_dropped": True}
    assert "left out" not in statusview.format_status(odd)
