"""Policy and gait files: round trip, refusal for another robot, and corrupt files."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest

from learning import store
from learning.baselines import two_motion
from learning.mdp import GaitMDP
from learning.qlearning import train_q
from learning.runs import TrainConfig, TrainResult
from learning.store import (
    FORMAT_VERSION,
    PolicyFileError,
    PolicyFileMissingError,
    PolicyMismatchError,
    load,
    save_gait,
    save_result,
)
from wormcore.errors import WormdError
from wormcore.params import Course, Geometry, RobotParams

CONFIG = TrainConfig(algorithm="q-learning", alpha=0.7, gamma=0.4, trials=60, steps=20, seed=3)


@pytest.fixture(scope="module")
def three() -> GaitMDP:
    mdp = GaitMDP(RobotParams(n_segments=3))
    mdp.tables()
    return mdp


@pytest.fixture(scope="module")
def result(three) -> TrainResult:
    return train_q(three, CONFIG)


@pytest.fixture
def saved(tmp_path, three, result):
    return save_result(tmp_path / "q3.npz", three, result)


def test_a_policy_round_trips(saved, three, result, tmp_path):
    stored = load(saved, three)
    assert stored.kind == "policy"
    assert stored.algorithm == "q-learning"
    assert stored.config == CONFIG
    assert stored.params == three.params
    assert stored.working == (0, 1, 2)
    assert stored.working_mask == (True, True, True)
    assert stored.levels_deg == three.levels_deg
    assert stored.greedy_cycle == result.greedy_cycle
    assert stored.greedy_path == result.greedy_path
    assert stored.arrays["q"].tobytes() == result.arrays["q"].tobytes()
    assert stored.trial_rewards.tobytes() == result.trial_rewards.tobytes()
    assert stored.table_bytes == result.table_bytes
    assert stored.version == FORMAT_VERSION
    assert stored.extra == result.extra
    # The gait is also stored as angle vectors.
    with np.load(saved) as archive:
        np.testing.assert_array_equal(
            archive["greedy_cycle_deg"], three.angles_deg(result.greedy_cycle)
        )
        meta = json.loads(str(archive["meta"]))
    assert meta["params"]["geometry"]["link_length_mm"] == 50.0
    assert meta["params"]["course"]["wall_width_mm"] == 250.0
    assert meta["working_mask"] == [True, True, True]
    # The atomic write leaves nothing beside the file, and overwrites in place.
    save_result(saved, three, result)
    assert [p.name for p in tmp_path.iterdir()] == ["q3.npz"]


def test_a_gait_with_a_failed_segment_round_trips(tmp_path):
    mdp = GaitMDP(
        RobotParams(n_segments=4, course=Course(narrowings=((500.0, 900.0, 220.0),))),
        working=(0, 1, 3),
    )
    gait = two_motion(mdp)
    path = save_gait(tmp_path / "gait.npz", mdp, gait.cycle, "two-motion")
    stored = load(path, mdp)
    assert (stored.kind, stored.name, stored.algorithm, stored.config) == (
        "gait",
        "two-motion",
        None,
        None,
    )
    assert stored.greedy_cycle == list(gait.cycle)
    assert stored.working_mask == (True, True, False, True)
    assert stored.params == mdp.params  # the narrowings survive JSON
    assert stored.trial_rewards.size == 0
    with pytest.raises(ValueError, match="outside"):
        save_gait(tmp_path / "bad.npz", mdp, [mdp.n_states], "bad")


def test_another_geometry_is_refused_naming_the_difference(saved):
    longer = GaitMDP(RobotParams(n_segments=3, geometry=Geometry(link_length_mm=60.0)))
    with pytest.raises(PolicyMismatchError) as info:
        load(saved, longer)
    message = str(info.value)
    assert "geometry.link_length_mm is 50.0 in the file but 60.0 here" in message
    assert "working segments is" not in message  # only what differs is named
    assert isinstance(info.value, WormdError)
    wider = GaitMDP(RobotParams(n_segments=3, course=Course(wall_width_mm=300.0)))
    with pytest.raises(PolicyMismatchError, match=r"course\.wall_width_mm is 250\.0"):
        load(saved, wider)


def test_another_working_mask_is_refused(tmp_path, three):
    mdp = GaitMDP(RobotParams(n_segments=4), working=(0, 1, 3))
    path = save_gait(tmp_path / "g.npz", mdp, two_motion(mdp).cycle, "two-motion")
    other = GaitMDP(RobotParams(n_segments=4), working=(0, 2, 3))
    with pytest.raises(
        PolicyMismatchError,
        match=r"working segments is \[0, 1, 3\] in the file "
        r"but \[0, 2, 3\] here",
    ):
        load(path, other)
    with pytest.raises(PolicyMismatchError, match="n_segments is 4 in the file but 3 here"):
        load(path, three)
    assert load(path).mismatches(mdp) == []


def test_a_missing_file():
    with pytest.raises(PolicyFileMissingError, match="does not exist"):
        load("/nonexistent/policy.npz")
    with pytest.raises(FileNotFoundError):
        load("/nonexistent/policy.npz")


@pytest.mark.parametrize("keep", [0, 10, 100, 0.5, 0.9])
def test_a_truncated_file_is_refused(saved, tmp_path, keep):
    data = saved.read_bytes()
    cut = int(len(data) * keep) if isinstance(keep, float) else keep
    bad = tmp_path / "cut.npz"
    bad.write_bytes(data[:cut])
    with pytest.raises(PolicyFileError, match=r"cut\.npz"):
        load(bad)


def test_flipped_bytes_are_refused(saved, tmp_path):
    data = bytearray(saved.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 8] = bytes(b ^ 0xFF for b in data[middle : middle + 8])
    bad = tmp_path / "flipped.npz"
    bad.write_bytes(bytes(data))
    with pytest.raises(PolicyFileError):
        load(bad)


def test_other_files_are_refused(tmp_path):
    text = tmp_path / "notes.npz"
    text.write_text("not a zip at all\n")
    with pytest.raises(PolicyFileError, match="not a readable policy file"):
        load(text)
    single = tmp_path / "array.npy"
    np.save(single, np.arange(3))
    with pytest.raises(PolicyFileError, match=r"single \.npy array"):
        load(single)
    plain = tmp_path / "plain.npz"
    np.savez(plain, x=np.arange(3))
    with pytest.raises(PolicyFileError, match="no meta record"):
        load(plain)
    other = tmp_path / "other.npz"
    np.savez(other, meta=np.array(json.dumps({"format": "something-else"})))
    with pytest.raises(PolicyFileError, match="not a wormd-policy file"):
        load(other)


def _rewrite(src, dst, change_meta=None, change_member=None):
    """Copy an archive, editing its meta JSON or one member, without fixing the checksum."""
    with np.load(src) as archive:
        members = {name: archive[name] for name in archive.files}
    meta = json.loads(str(members["meta"]))
    if change_meta:
        change_meta(meta)
    members["meta"] = np.array(json.dumps(meta))
    if change_member:
        change_member(members)
    np.savez(dst, **members)
    return dst


def test_an_edited_file_fails_its_checksum(saved, tmp_path):
    def tamper(members):
        members["array.q"] = members["array.q"] + 1.0

    bad = _rewrite(saved, tmp_path / "edited.npz", change_member=tamper)
    with pytest.raises(PolicyFileError, match="checksum"):
        load(bad)

    def retarget(meta):
        meta["working"] = [0, 1]

    with pytest.raises(PolicyFileError, match="checksum"):
        load(_rewrite(saved, tmp_path / "retargeted.npz", change_meta=retarget))


def test_a_newer_version_is_refused(saved, tmp_path, monkeypatch):
    # A file written by a future wormd (valid checksum) names the version it has.
    def newer(meta):
        meta["version"] = FORMAT_VERSION + 1
        meta.pop("checksum")
        with np.load(saved) as archive:
            members = {n: archive[n] for n in archive.files if n != "meta"}
        meta["checksum"] = store._checksum(meta, members)

    bad = _rewrite(saved, tmp_path / "future.npz", change_meta=newer)
    with pytest.raises(PolicyFileError, match=f"format version {FORMAT_VERSION + 1}, newer"):
        load(bad)


def test_a_malformed_record_with_a_valid_checksum_is_refused(saved, tmp_path):
    def broken(meta):
        meta["config"]["trials"] = -5  # TrainConfig refuses it
        meta.pop("checksum")
        with np.load(saved) as archive:
            members = {n: archive[n] for n in archive.files if n != "meta"}
        meta["checksum"] = store._checksum(meta, members)

    with pytest.raises(PolicyFileError, match="malformed record"):
        load(_rewrite(saved, tmp_path / "malformed.npz", change_meta=broken))


def test_a_failed_write_leaves_the_old_file(saved, three, result, monkeypatch):
    before = saved.read_bytes()

    def explode(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", explode)
    changed = dataclasses.replace(result, greedy_cycle=[0])
    with pytest.raises(OSError, match="disk full"):
        save_result(saved, three, changed)
    assert saved.read_bytes() == before
    assert [p.name for p in saved.parent.iterdir()] == [saved.name]
    assert zipfile.is_zipfile(saved)


def test_a_saved_file_follows_the_umask(three, result, tmp_path):
    old = os.umask(0o027)
    try:
        path = save_result(tmp_path / "g.npz", three, result)
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o640  # not mkstemp's 0600


WRITER = """
import sys, numpy as np
from learning.mdp import GaitMDP
from learning.store import save_gait
from wormcore.params import RobotParams
mdp = GaitMDP(RobotParams(n_segments=3))
path = sys.argv[1]
i = 0
print("ready", flush=True)
while True:  # rewrite the gait file over and over until killed
    save_gait(path, mdp, [i % 6, 6 + i % 6], f"gait-{i}")
    i += 1
"""


@pytest.mark.timeout(60)
def test_a_writer_killed_with_sigkill_mid_write_leaves_a_good_file(tmp_path):
    path = tmp_path / "learned-012.npz"
    for attempt in range(5):
        writer = subprocess.Popen(
            [sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True
        )
        assert writer.stdout is not None
        assert writer.stdout.readline().strip() == "ready"
        time.sleep(0.2 + 0.13 * attempt)  # somewhere in the middle of some write
        writer.send_signal(signal.SIGKILL)
        writer.wait()
        stored = load(path)  # the last complete write, never a torn one
        assert stored.kind == "gait" and (stored.name or "").startswith("gait-")
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != path.name]
    assert all(name.endswith(".tmp") for name in leftovers)  # at most the killed write's temp


def _resealed(saved, dst, change_meta):
    """Copy an archive with its meta edited and the checksum recomputed (a forged file)."""

    def edit(meta):
        change_meta(meta)
        meta.pop("checksum")
        with np.load(saved) as archive:
            members = {n: archive[n] for n in archive.files if n != "meta"}
        meta["checksum"] = store._checksum(meta, members)

    return _rewrite(saved, dst, change_meta=edit)


@pytest.mark.parametrize("levels", [[0.0, float("nan"), 40.0], [0.0, 1e9, 2e9]])
def test_levels_that_are_not_angles_are_refused_even_with_a_valid_checksum(saved, tmp_path, levels):
    def forge(meta):
        meta["levels_deg"] = levels[: len(meta["levels_deg"])] + meta["levels_deg"][len(levels) :]

    with pytest.raises(PolicyFileError, match="malformed record"):
        load(_resealed(saved, tmp_path / "forged.npz", forge))


@pytest.mark.timeout(10)
def test_a_fifo_named_like_a_gait_file_is_refused_without_waiting(tmp_path):
    fifo = tmp_path / "learned-012.npz"
    os.mkfifo(fifo)
    started = time.monotonic()
    with pytest.raises(PolicyFileError, match="is a FIFO: only regular files are read"):
        load(fifo)
    assert time.monotonic() - started < 2.0


def test_a_symlink_and_a_directory_are_refused(saved, tmp_path):
    link = tmp_path / "learned-link.npz"
    link.symlink_to(saved)
    with pytest.raises(PolicyFileError, match="is a symbolic link: only regular files"):
        load(link)
    folder = tmp_path / "learned-dir.npz"
    folder.mkdir()
    with pytest.raises(PolicyFileError, match="is a directory: only regular files"):
        load(folder)


def test_oversized_files_and_members_are_refused_before_loading(saved, monkeypatch):
    monkeypatch.setattr(store, "MAX_FILE_BYTES", saved.stat().st_size - 1)
    with pytest.raises(PolicyFileError, match="more than a policy file may"):
        load(saved)
    monkeypatch.setattr(store, "MAX_FILE_BYTES", 1 << 30)
    with zipfile.ZipFile(saved) as archive:
        largest = max(info.file_size for info in archive.infolist())
    monkeypatch.setattr(store, "MAX_MEMBER_BYTES", largest - 1)
    loaded: list[object] = []
    monkeypatch.setattr(np, "load", lambda *a, **k: loaded.append(a))
    with pytest.raises(PolicyFileError, match="would decompress to"):
        load(saved)
    assert loaded == []  # refused from the archive's directory, nothing decompressed


def test_members_each_under_the_cap_but_too_many_in_all_are_refused(saved, monkeypatch):
    with zipfile.ZipFile(saved) as archive:
        total = sum(info.file_size for info in archive.infolist())
    load(saved, max_decompressed_bytes=total)  # exactly at the budget: loads
    loaded: list[object] = []
    monkeypatch.setattr(np, "load", lambda *a, **k: loaded.append(a))
    with pytest.raises(PolicyFileError, match=rf"would decompress to {total} bytes in all"):
        load(saved, max_decompressed_bytes=total - 1)
    assert loaded == []  # refused from the archive's directory, nothing decompressed


def test_a_written_file_is_group_readable_and_no_more(tmp_path, three, result):
    old = os.umask(0o002)
    try:
        path = save_result(tmp_path / "mode.npz", three, result)
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o640
