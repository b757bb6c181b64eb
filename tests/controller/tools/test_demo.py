"""`make demo`: wormd in its own process, driven by wormctl, walks forward and stops cleanly."""

from __future__ import annotations

import re

import pytest

from controller.tools import demo


@pytest.mark.timeout(240)
def test_demo_commissions_walks_loses_a_segment_walks_on_and_stops_the_daemon(capsys):
    assert demo.main(["--seconds", "3"]) == 0
    out = capsys.readouterr().out
    assert "$ wormctl scan" in out and "$ wormctl selftest --yes" in out
    assert "$ wormctl walk" in out and "$ wormctl stop" in out
    assert "$ wormctl fault inject 2 dead --segment" in out
    # a dead segment shows as no reply, or (commanded to contract first) as not moving
    assert re.search(r"failure detected +segment 2 \((no_reply|does_not_move)\)", out), out
    walked = re.search(r"walked \(true position\) +(\d+\.\d) mm", out)
    assert walked is not None and float(walked.group(1)) > 50.0, out
    after = re.search(r"speed on five segments +(-?\d+\.\d) mm/s", out)
    assert after is not None and float(after.group(1)) > 10.0, out
    assert "state: holding" in out  # the status table after stop
    assert "wormd stopped with exit status 0" in out


@pytest.mark.timeout(60)
def test_demo_without_the_fault(capsys):
    assert demo.main(["--seconds", "2", "--fault-segment", "-1", "--no-commission"]) == 0
    out = capsys.readouterr().out
    assert "fault inject" not in out and "wormd stopped with exit status 0" in out


def test_demo_rejects_a_bad_argument(capsys):
    with pytest.raises(SystemExit) as exc:
        demo.main(["--seconds", "0"])
    assert exc.value.code == 2
    assert "--seconds must be positive" in capsys.readouterr().err
