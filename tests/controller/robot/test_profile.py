"""The calibration profile: its file (atomic, readable, strict) and what the detectors ask of it."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import math
import os
import stat
from pathlib import Path

import pytest
import yaml

from controller.robot.profile import (
    GRIP_SENSE_FRACTION,
    PROFILE_VERSION,
    RELEASE_FRACTION,
    LineInfo,
    Profile,
    ProfileError,
    RobotIdentity,
    SegmentProfile,
    ServoProfile,
    grip_levels_ma,
    load_profile,
    profile_age_s,
    profile_path,
    render_profile,
    save_profile,
)
from controller.robot.segments import ServoMap
from wormcore.errors import WormdError

IDS = ((1, 2, 3, 4), (5, 6, 7, 8), (9, 10, 11, 12))
RUN = "run `wormctl commission` then `wormctl calibrate zero` and `wormctl calibrate press`"


def make_profile(*, press: bool = True, walls: tuple[bool, ...] = (True, True, False)) -> Profile:
    """A profile of a 3-segment robot: segments 0 and 1 met the wall, segment 2 did not."""
    servos = []
    for k, group in enumerate(IDS):
        for slot, sid in enumerate(group):
            wall = press and walls[k]
            curve = ((2.0, 100.0 + sid), (4.0, 210.0), (6.0, 330.0)) if wall else ()
            servos.append(
                ServoProfile(
                    servo_id=sid,
                    sign=(1, -1, -1, 1)[slot],
                    offset_deg=0.5 * sid - 3.0,
                    idle_ma=40.0 + sid if press else None,
                    moving_ma=150.0 if press else None,
                    hold_ma=(40.0 + sid + 330.0) if wall else None,
                    contact_deg=70.0 + k if wall else None,
                    press_ma_per_deg=55.0 if wall else None,
                    press_curve=curve,
                )
            )
    segments: tuple[SegmentProfile, ...] = ()
    if press:
        segments = tuple(
            SegmentProfile(
                k, 70.0 + k if walls[k] else None, *grip_levels_ma(150.0, 380.0), hold_depth_deg=6.0
            )
            for k in range(3)
        )
    return Profile(
        version=PROFILE_VERSION,
        created_at="2024-05-01T12:00:00Z",
        robot=RobotIdentity(3, IDS),
        line=LineInfo("/dev/ttyUSB0", 115200, False, 0.00123),
        servos=tuple(servos),
        stall_current_ma=1800.0,
        grip_fraction=0.3,
        zero_calibrated=True,
        press_calibrated=press,
        segments=segments,
        notes=("calibrate press: segment 2: no wall within reach",) if press else (),
    )


# ---------------------------------------------------------------------------------------------
# The file


def test_round_trip_through_the_file(tmp_path: Path) -> None:
    path = profile_path(tmp_path)
    original = make_profile()
    save_profile(path, original)
    assert path.name == "profile.yaml"
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
    loaded = load_profile(path, IDS)
    assert loaded == original
    assert loaded.servo(6).press_curve == original.servo(6).press_curve


def test_the_file_is_readable_and_says_what_made_it_and_when(tmp_path: Path) -> None:
    path = tmp_path / "profile.yaml"
    save_profile(path, make_profile())
    text = path.read_text()
    header = [line for line in text.splitlines() if line.startswith("#")]
    assert "version 1" in header[0] and "wormd" in header[0]
    assert "`wormctl calibrate zero` and `wormctl calibrate press`" in text
    assert "2024-05-01T12:00:00Z" in header[1]
    assert "/dev/ttyUSB0" in "".join(header)
    assert "press_curve: [[2.0, 106.0], [4.0, 210.0], [6.0, 330.0]]" in text
    assert "servo_ids: [[1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12]]" in text
    data = yaml.safe_load(text)
    assert data["version"] == 1 and data["servos"][0]["servo_id"] == 1


def test_save_replaces_the_file_atomically(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "state" / "profile.yaml"
    save_profile(path, make_profile(press=False))  # the directory is made
    first = path.read_bytes()

    def broken_replace(src: object, dst: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(ProfileError, match=r"cannot write the profile .*No space left"):
        save_profile(path, make_profile())
    assert path.read_bytes() == first  # the old profile stands
    assert os.listdir(path.parent) == ["profile.yaml"]  # and no temporary file is left
    monkeypatch.undo()
    save_profile(path, make_profile())
    assert load_profile(path).press_calibrated
    assert os.listdir(path.parent) == ["profile.yaml"]


def test_a_missing_profile_names_the_commands_to_run(tmp_path: Path) -> None:
    path = tmp_path / "profile.yaml"
    with pytest.raises(ProfileError) as err:
        load_profile(path)
    assert str(err.value) == f"no profile at {path}: {RUN}"
    assert isinstance(err.value, WormdError)


def test_corrupt_yaml_is_a_profile_error(tmp_path: Path) -> None:
    path = tmp_path / "profile.yaml"
    path.write_text("version: 1\nservos: [unclosed\n")
    with pytest.raises(ProfileError, match=r"profile.yaml: corrupt \(invalid YAML"):
        load_profile(path)
    path.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ProfileError, match=r"corrupt .not UTF-8"):
        load_profile(path)
    path.write_text("- just\n- a list\n")
    with pytest.raises(ProfileError, match="not a profile"):
        load_profile(path)


def _written(tmp_path: Path, change: object) -> Path:
    data = yaml.safe_load(render_profile(make_profile()))
    assert callable(change)
    change(data)
    path = tmp_path / "profile.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_another_version_is_refused(tmp_path: Path) -> None:
    path = _written(tmp_path, lambda d: d.update(version=2))
    with pytest.raises(ProfileError, match="profile version 2, but this wormd reads version 1"):
        load_profile(path)


def test_the_profile_of_another_robot_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "profile.yaml"
    save_profile(path, make_profile())
    with pytest.raises(ProfileError, match="another robot: it is of a robot of 3 segments, the "):
        load_profile(path, (*IDS, (13, 14, 15, 16)))
    other = ((1, 2, 3, 4), (5, 6, 7, 8), (9, 10, 11, 20))
    with pytest.raises(ProfileError, match=r"segment 2 has servo IDs \[9, 10, 11, 12\]"):
        load_profile(path, other)
    with pytest.raises(ProfileError, match="another robot"):
        make_profile().servo_map(ServoMap.build(other))


def test_a_number_that_is_not_finite_is_named_with_its_key_and_line(tmp_path: Path) -> None:
    path = _written(tmp_path, lambda d: d["servos"][3].update(idle_ma=math.nan))
    with pytest.raises(ProfileError) as err:
        load_profile(path)
    message = str(err.value)
    assert "servos[3].idle_ma" in message and "nan" in message
    line = next(
        i + 1 for i, text in enumerate(path.read_text().splitlines()) if ".nan" in text.lower()
    )
    assert f"profile.yaml:{line}:" in message
    path = _written(tmp_path, lambda d: d["servos"][0]["press_curve"][1].__setitem__(1, math.inf))
    with pytest.raises(ProfileError, match=r"servos\[0\].press_curve\[1\]\[1\]"):
        load_profile(path)


def test_unknown_and_missing_keys_are_named(tmp_path: Path) -> None:
    path = _written(tmp_path, lambda d: d["servos"][1].update(idle_mA=40))
    with pytest.raises(ProfileError, match=r"unknown key servos\[1\].idle_mA .did you mean"):
        load_profile(path)
    path = _written(tmp_path, lambda d: d["servos"][2].pop("sign"))
    with pytest.raises(ProfileError, match=r"servos\[2\].sign: missing"):
        load_profile(path)
    path = _written(tmp_path, lambda d: d.pop("robot"))
    with pytest.raises(ProfileError, match="robot: missing"):
        load_profile(path)


def test_inconsistent_records_are_refused(tmp_path: Path) -> None:
    path = _written(tmp_path, lambda d: d["servos"].pop())
    with pytest.raises(ProfileError, match=r"one entry per servo of robot\.servo_ids"):
        load_profile(path)
    path = _written(tmp_path, lambda d: d["segments"][0].update(release_ma=900))
    with pytest.raises(ProfileError, match="must be below grip_threshold_ma"):
        load_profile(path)
    path = _written(tmp_path, lambda d: d["servos"][0].update(press_curve=[[4, 1], [2, 2]]))
    with pytest.raises(ProfileError, match="increasing"):
        load_profile(path)
    path = _written(tmp_path, lambda d: d.update(created_at="yesterday"))
    with pytest.raises(ProfileError, match="ISO 8601"):
        load_profile(path)
    with pytest.raises(ValueError, match="finite"):
        dataclasses.replace(make_profile().servo(1), contact_deg=math.nan)


# ---------------------------------------------------------------------------------------------
# What the detectors ask of it


def test_expected_load_interpolates_the_curve_and_extrapolates_by_its_slope() -> None:
    p = make_profile()
    assert p.expected_load_ma(1, 0.0) == 0.0
    assert p.expected_load_ma(1, -3.0) == 0.0
    assert p.expected_load_ma(1, 1.0) == pytest.approx(101.0 / 2)  # from zero to the first point
    assert p.expected_load_ma(1, 3.0) == pytest.approx((101.0 + 210.0) / 2)
    assert p.expected_load_ma(1, 6.0) == pytest.approx(330.0)
    assert p.expected_load_ma(1, 10.0) == pytest.approx(330.0 + 4 * 55.0)  # beyond: the slope
    # capped at what the max torque lets it draw (a fraction of the stall current, less idle)
    assert p.expected_load_ma(1, 100.0) == pytest.approx(1800.0 - 41.0)
    assert p.expected_load_ma(1, 100.0, max_torque_pct=30) == pytest.approx(540.0 - 41.0)
    assert p.expected_current_ma(1, 6.0) == pytest.approx(41.0 + 330.0)


def test_a_servo_that_found_no_wall_follows_the_robots_slope() -> None:
    p = make_profile()
    assert p.servo(9).press_curve == ()
    assert p.expected_load_ma(9, 4.0) == pytest.approx(4 * 55.0)
    nowhere = make_profile(walls=(False, False, False))
    assert nowhere.expected_load_ma(1, 4.0) is None


def test_the_contact_is_none_where_no_wall_was_within_reach() -> None:
    p = make_profile()
    assert p.contact_deg(0) == 70.0
    assert p.contact_deg(1) == 71.0
    assert p.contact_deg(2) is None


def test_grip_threshold_and_release_lie_between_moving_and_holding() -> None:
    threshold, release = grip_levels_ma(150.0, 550.0)
    assert threshold == pytest.approx(150.0 + GRIP_SENSE_FRACTION * 400.0) == 350.0
    assert release == pytest.approx(150.0 + RELEASE_FRACTION * 400.0) == 250.0
    assert 150.0 < release < threshold < 550.0
    p = make_profile()
    assert p.grip_threshold_ma(0) == pytest.approx(265.0)
    assert p.release_ma(0) == pytest.approx(207.5)
    assert p.grip_current_ma == pytest.approx(540.0)


def test_the_grip_depth_is_where_the_expected_current_reaches_the_grip_current() -> None:
    p = make_profile()
    depth = p.grip_depth_deg(0, IDS[0])
    assert depth is not None
    mean = sum(p.expected_current_ma(sid, depth) or 0.0 for sid in IDS[0]) / 4
    assert mean == pytest.approx(p.grip_current_ma, abs=0.5)
    assert 6.0 < depth < 10.0


def test_without_a_press_calibration_the_currents_are_refused() -> None:
    p = make_profile(press=False)
    with pytest.raises(ProfileError, match="no press calibration: run `wormctl calibrate press`"):
        p.expected_load_ma(1, 2.0)
    with pytest.raises(ProfileError, match="calibrate press"):
        p.grip_threshold_ma(0)


def test_the_profile_servo_map_replaces_the_configs_offsets_and_signs() -> None:
    p = make_profile()
    config = ServoMap.build(IDS, limits_deg=(0.0, 110.0))  # offsets 0, "TO BE MEASURED"
    servo_map = p.servo_map(config)
    assert servo_map.limits_deg == (0.0, 110.0)
    assert servo_map.offsets_deg[7] == pytest.approx(0.5)
    assert servo_map.servo_goal_deg(7, 20.0) == pytest.approx(-10.0 + 0.5)
    unzeroed = dataclasses.replace(p, zero_calibrated=False, press_calibrated=False, segments=())
    with pytest.raises(ProfileError, match="no zero calibration"):
        unzeroed.servo_map(config)


def test_age_and_how_a_person_reads_it() -> None:
    p = make_profile()
    now = dt.datetime(2024, 5, 1, 15, 0, tzinfo=dt.UTC)
    assert profile_age_s(p, now) == pytest.approx(3 * 3600.0)
    text = p.text(now)
    assert "written 2024-05-01T12:00:00Z (3 h ago)" in text
    assert "no wall" in text and "note: calibrate press: segment 2" in text
    data = p.as_dict()
    assert json.loads(json.dumps(data)) == data
    assert data["segments"][2]["contact_deg"] is None
    assert data["line"]["transaction_s"] == pytest.approx(0.00123)
