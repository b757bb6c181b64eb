"""`make demo` walks the simulated robot forward through the bus and exits 0."""

from __future__ import annotations

import pytest

from controller import demo


@pytest.mark.timeout(30)
def test_demo_walks_forward(capsys):
    assert demo.main(["--cycles", "2", "--url", "sim://demo-test?segments=6"]) == 0
    out = capsys.readouterr().out
    assert "toward the target" in out
    assert "mm per step" in out


def test_demo_rejects_a_bad_argument(capsys):
    with pytest.raises(SystemExit) as exc:
        demo.main(["--cycles", "0"])
    assert exc.value.code == 2
    assert "--cycles must be at least 1" in capsys.readouterr().err
