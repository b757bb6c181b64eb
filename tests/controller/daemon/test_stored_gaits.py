"""The learned gaits the daemon finds in its state directory at start, and what it refuses."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from controller.daemon import learn
from controller.daemon.learn import load_stored_gaits
from learning.mdp import GaitMDP
from learning.store import MAX_FILE_BYTES, save_gait
from wormcore.params import RobotParams

PARAMS = RobotParams(n_segments=4)


def _save(state: Path, name: str, levels: tuple[float, ...]) -> Path:
    mdp = GaitMDP(PARAMS, (0, 1, 2), levels, dense=False)
    cycle = [mdp.state_of((len(levels) - 1, 0, 0)), mdp.state_of((0, len(levels) - 1, 0))]
    return save_gait(state / f"{name}.npz", mdp, cycle, name)


def test_a_gait_on_the_daemons_levels_loads(tmp_path):
    _save(tmp_path, "learned-012", (0.0, 20.0, 40.0, 60.0, 80.0, 100.0))
    gaits, _refined, problems = load_stored_gaits(tmp_path, PARAMS)
    assert problems == [] and list(gaits) == ["learned-012"]


def test_a_gait_on_other_angle_levels_is_refused_with_both_named(tmp_path):
    path = _save(tmp_path, "learned-012", (0.0, 25.0, 50.0, 75.0, 100.0))
    gaits, _refined, problems = load_stored_gaits(tmp_path, PARAMS)
    assert gaits == {}
    [problem] = problems
    assert problem["file"] == str(path)
    assert "learned on angle levels [0.0, 25.0, 50.0, 75.0, 100.0] deg" in problem["error"]
    assert "this daemon walks [0.0, 20.0, 40.0, 60.0, 80.0, 100.0]" in problem["error"]


def test_a_stale_temporary_that_cannot_be_removed_is_reported_not_fatal(tmp_path, monkeypatch):
    stale = tmp_path / ".learned-012.npz.abc.tmp"
    stale.write_bytes(b"half a file")
    _save(tmp_path, "learned-012", (0.0, 20.0, 40.0, 60.0, 80.0, 100.0))
    real_unlink = Path.unlink

    def read_only(self: Path, missing_ok: bool = False) -> None:
        if self.suffix == ".tmp":
            raise PermissionError(13, "Read-only file system", str(self))
        real_unlink(self, missing_ok=missing_ok)

    monkeypatch.setattr(Path, "unlink", read_only)
    gaits, _refined, problems = load_stored_gaits(tmp_path, PARAMS)
    assert list(gaits) == ["learned-012"]  # the start goes on
    [problem] = problems
    assert problem["file"] == str(stale)
    assert "stale temporary not removed" in problem["error"] and "Read-only" in problem["error"]


@pytest.mark.parametrize("kind", ["fifo", "symlink"])
def test_what_is_not_a_regular_file_is_refused(tmp_path, kind):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    target = _save(elsewhere, "learned-012", (0.0, 20.0, 40.0, 60.0, 80.0, 100.0))
    state = tmp_path / "state"
    state.mkdir()
    path = state / "learned-012.npz"
    if kind == "fifo":
        os.mkfifo(path)
    else:
        path.symlink_to(target)
    gaits, _refined, problems = load_stored_gaits(state, PARAMS)
    assert gaits == {}
    assert "only regular files are read" in problems[0]["error"]


def test_a_file_that_would_unpack_beyond_the_robots_budget_is_refused(tmp_path, monkeypatch):
    # a six-segment robot's largest file (the Actor-Critic's tables over all six) is ~10 MB:
    # the daemon reads up to MAX_FILE_BYTES unpacked, a bigger robot's budget grows with it
    assert learn.stored_file_budget_bytes(6) == MAX_FILE_BYTES
    assert learn.stored_file_budget_bytes(8) == 2 * 17 * 6**8 * 8
    path = _save(tmp_path, "learned-012", (0.0, 20.0, 40.0, 60.0, 80.0, 100.0))
    monkeypatch.setattr(learn, "stored_file_budget_bytes", lambda n_segments: 1000)
    gaits, _refined, problems = load_stored_gaits(tmp_path, PARAMS)
    assert gaits == {}
    [problem] = problems
    assert problem["file"] == str(path)
    assert "bytes in all, more than a policy file of this robot holds (1000)" in problem["error"]
