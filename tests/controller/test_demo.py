"""`make demo`: wormd in its own process, driven by wormctl, walks forward and stops cleanly."""

from __future__ import annotations

import re

import pytest

from controller import demo


@pytest.mark.timeout(90)
def test_demo_walks_forward_and_stops_the_daemon(capsys):
    assert demo.main(["--seconds", "3"]) == 0
    out = capsys.readouterr().out
    assert "$ wormctl walk" in out and "$ wormctl stop" in out
    walked = re.search(r"walked (\d+\.\d) mm", out)
    assert walked is not None and float(walked.group(1)) > 50.0, out
    assert "state: holding" in out  # the status table after stop
    assert "wormd stopped with exit status 0" in out


def test_demo_rejects_a_bad_argument(capsys):
    with pytest.raises(SystemExit) as exc:
        demo.main(["--seconds", "0"])
    assert exc.value.code == 2
    assert "--seconds must be positive" in capsys.readouterr().err
