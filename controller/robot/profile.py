"""The robot's calibration profile: what commissioning measured, and what the detectors ask of it.

The profile lives at ``<state_dir>/profile.yaml``. ``wormctl calibrate zero`` writes each servo's
sign and offset (the present positions with the links held straight, each sign checked by a
small move); ``wormctl calibrate press`` adds, per servo, the currents it draws idle (torque on,
still), moving (at full speed in free air) and holding a press on the wall, the angle at which
its segment met the wall, and the current against press depth. Every number in it comes from a
measurement on this robot; none from the onboard model's :class:`~wormcore.params.ServoSpec`
(the datasheet's stall current, kept beside them, is the one exception: the cap a press is
bounded by).

The file is YAML a person can read, with a header comment saying what wrote it and when; it is
versioned (:data:`PROFILE_VERSION`) and written atomically (a temporary file, fsync, rename,
mode 0640). :func:`load_profile` is strict: a missing file, YAML that does not parse, another
version, a profile of another robot (its segment count or servo IDs differ from the config's),
an unknown or missing key, a number that is not finite: each is a :class:`ProfileError` naming
the file, the key and what to do.

What the detectors take from it (:class:`Profile`):

* :meth:`Profile.servo_map`: the per-servo signs and offsets, in place of the config's "TO BE
  MEASURED" offsets.
* :meth:`Profile.contact_deg`: per segment, the angle at which it met the wall when calibrated
  (None: no wall within its reach then).
* :meth:`Profile.expected_load_ma`: the load current (above idle) a servo draws at a press depth
  (segment degrees past contact), interpolating its measured curve; beyond the curve, its slope.
* :meth:`Profile.grip_threshold_ma` and :meth:`Profile.release_ma`: per segment, the mean current
  of its servos above which it grips, and below which a grip has let go.

The grip threshold is placed a fraction (:data:`GRIP_SENSE_FRACTION`, one half) of the way from
the segment's measured moving current to its measured holding current, and the release a
quarter of the way (:data:`RELEASE_FRACTION`). Relative to the two measurements, not a fraction
of the stall current, because the current a press draws differs from robot to robot (the servos'
current per press depth varied 0.4x to 2.5x of the model on the emulators of issue 14): a fixed
fraction of stall sits below the free-moving current on one robot and beyond any press on
another, while the free-moving and the holding current bracket a grip on every robot. Halfway
leaves equal margins against the two mistakes: a segment moving in free air (with whatever its
servos draw fighting each other, which the measured moving current includes) must stay below
it, and a press lighter than calibrated (a compliant wall, a weaker servo) must still pass it.
The release sits below the threshold (hysteresis) and still above the moving current, so that a
segment moving away from the wall at full speed reads as let go. The holding current is measured
at the press depth at which the segment's servos draw the grip current (``grip_fraction`` of the
datasheet's stall current: the press a grip holds, issue 14 part 4), or at the deepest press the
wall and the mechanism allowed when they did not reach it.
"""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import datetime as dt
import math
import os
import statistics
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import yaml

from controller.robot.segments import DEFAULT_GRIP_FRACTION, ServoMap
from wormcore.cliutil import VERSION
from wormcore.errors import WormdError
from wormcore.settings import (
    KeyPathError,
    Section,
    YamlLoader,
    as_plain,
    dotted,
    line_of,
    load_dataclass,
    show,
    spec,
)

__all__ = [
    "DEFAULT_GRIP_FRACTION",
    "GRIP_SENSE_FRACTION",
    "PROFILE_MODE",
    "PROFILE_NAME",
    "PROFILE_VERSION",
    "RELEASE_FRACTION",
    "LineInfo",
    "Profile",
    "ProfileError",
    "RobotIdentity",
    "SegmentProfile",
    "ServoProfile",
    "grip_levels_ma",
    "load_profile",
    "now_iso",
    "profile_age_s",
    "profile_from_mapping",
    "profile_path",
    "render_profile",
    "save_profile",
]

#: The version of the profile's file format this wormd reads and writes.
PROFILE_VERSION: Final = 1
#: The profile's file name, in the state directory.
PROFILE_NAME: Final = "profile.yaml"
#: The profile file's mode: the daemon writes it, its group may read it.
PROFILE_MODE: Final = 0o640
#: The grip threshold: this fraction of the way from the moving to the holding current.
GRIP_SENSE_FRACTION: Final = 0.5
#: The release current: this fraction of the way from the moving to the holding current.
RELEASE_FRACTION: Final = 0.25

#: What to run when there is no usable profile.
_RUN: Final = "run `wormctl commission` then `wormctl calibrate zero` and `wormctl calibrate press`"
_RUN_PRESS: Final = "run `wormctl calibrate press`"


class ProfileError(WormdError):
    """The calibration profile is missing, unreadable, of another version or robot, or lacks the
    calibration asked of it; the message names the file and what to run."""


def profile_path(state_dir: str | os.PathLike[str]) -> Path:
    """Where the profile of a daemon with this state directory lives."""
    return Path(state_dir) / PROFILE_NAME


def now_iso() -> str:
    """The time now as the profile writes it: ISO 8601, UTC, to the second."""
    return dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _parse_time(text: str) -> dt.datetime | None:
    try:
        when = dt.datetime.fromisoformat(text)
    except ValueError:
        return None
    return when if when.tzinfo is not None else None


def grip_levels_ma(moving_ma: float, hold_ma: float) -> tuple[float, float]:
    """(grip threshold, release current) of a segment from its mean moving and holding current
    (see the module docstring for why these fractions)."""
    span = hold_ma - moving_ma
    return moving_ma + GRIP_SENSE_FRACTION * span, moving_ma + RELEASE_FRACTION * span


def _finite_floats(section: object) -> None:
    """Raise KeyPathError for any float field (or float in a tuple) that is not finite."""
    for f in dataclasses.fields(section):  # type: ignore[arg-type]
        value = getattr(section, f.name)
        items: list[tuple[tuple[str | int, ...], object]] = [((f.name,), value)]
        if isinstance(value, tuple):
            items = []
            for i, item in enumerate(value):
                if isinstance(item, tuple):
                    items.extend(((f.name, i, j), x) for j, x in enumerate(item))
                else:
                    items.append(((f.name, i), item))
        for parts, item in items:
            if isinstance(item, float) and not math.isfinite(item):
                raise KeyPathError(parts, f"expected a finite number, got {show(item)}")


# ---------------------------------------------------------------------------------------------
# The records


@dataclass(frozen=True)
class RobotIdentity(Section):
    """Which robot the profile was measured on: its segments and their servo IDs."""

    segments: int = field(metadata=spec("number of segments", low=1))
    servo_ids: tuple[tuple[int, ...], ...] = field(
        metadata=spec("per segment, tail first, its servo IDs (near A, near C, far A, far C)")
    )

    def _check(self) -> None:
        if len(self.servo_ids) != self.segments:
            raise KeyPathError(
                ("servo_ids",),
                f"expected {self.segments} lists of servo IDs (segments is {self.segments}), "
                f"got {len(self.servo_ids)}",
            )


@dataclass(frozen=True)
class LineInfo(Section):
    """The line the profile was measured on."""

    port: str = field(metadata=spec("the serial port (or sim:// URL)"))
    baud: int = field(metadata=spec("the line's baud rate", low=1))
    echo: bool = field(metadata=spec("whether the adapter echoes the host's bytes"))
    transaction_s: float | None = field(
        default=None,
        metadata=spec("median time of one read transaction, measured (null: not measured)", low=0),
    )

    def _check(self) -> None:
        _finite_floats(self)


@dataclass(frozen=True)
class ServoProfile(Section):
    """One servo: its calibration, and what it drew during the press calibration (mA).

    The currents are None until ``calibrate press`` has run; ``contact_deg`` is the segment angle
    its position implied at the wall (None: its segment found no wall within reach), and
    ``press_curve`` its load current (above idle, mA) at press depths (segment degrees past
    contact), deepest last; ``press_ma_per_deg`` the curve's slope (a least-squares line through
    zero), used beyond the curve.
    """

    servo_id: int = field(metadata=spec("servo ID", low=1, high=127))
    sign: int = field(metadata=spec("+1 or -1", choices=(1, -1), expected="+1 or -1"))
    offset_deg: float = field(
        metadata=spec("servo position (deg) with the links straight", low=-180.0, high=180.0)
    )
    idle_ma: float | None = field(
        default=None, metadata=spec("current with torque on, still, in free air", low=0.0)
    )
    moving_ma: float | None = field(
        default=None, metadata=spec("current moving at full speed in free air", low=0.0)
    )
    hold_ma: float | None = field(
        default=None, metadata=spec("current holding a press on the wall", low=0.0)
    )
    contact_deg: float | None = field(
        default=None, metadata=spec("segment angle its position implied at the wall")
    )
    press_ma_per_deg: float | None = field(
        default=None, metadata=spec("load current per degree of press depth", low=0.0)
    )
    press_curve: tuple[tuple[float, float], ...] = field(
        default=(), metadata=spec("[press depth (deg), load current above idle (mA)], deepest last")
    )

    def _check(self) -> None:
        _finite_floats(self)
        depths = [depth for depth, _ in self.press_curve]
        for i, depth in enumerate(depths):
            if not depth > 0.0 or (i and depth <= depths[i - 1]):
                raise KeyPathError(
                    ("press_curve", i, 0),
                    f"press depths must be > 0 and increasing, got {show(depths)}",
                )

    def load_ma(self, depth_deg: float, slope_ma_per_deg: float | None = None) -> float | None:
        """The load current at ``depth_deg`` from this servo's curve (None without one); beyond
        the curve, ``slope_ma_per_deg`` (default its own slope)."""
        slope = self.press_ma_per_deg if slope_ma_per_deg is None else slope_ma_per_deg
        if not self.press_curve:
            return None if slope is None else max(depth_deg, 0.0) * slope
        if depth_deg <= 0.0:
            return 0.0
        depths = [0.0, *(d for d, _ in self.press_curve)]
        loads = [0.0, *(max(load, 0.0) for _, load in self.press_curve)]
        if depth_deg >= depths[-1]:
            beyond = slope if slope is not None else 0.0
            return loads[-1] + beyond * (depth_deg - depths[-1])
        i = bisect.bisect_right(depths, depth_deg)
        d0, d1 = depths[i - 1], depths[i]
        return loads[i - 1] + (loads[i] - loads[i - 1]) * (depth_deg - d0) / (d1 - d0)


@dataclass(frozen=True)
class SegmentProfile(Section):
    """One segment: where it met the wall, and the currents that say it grips (mA, the mean of
    its servos, as :class:`~controller.robot.segments.GripSensor` compares)."""

    index: int = field(metadata=spec("segment index (0 = tail)", low=0))
    contact_deg: float | None = field(
        metadata=spec("angle at which it met the wall (null: no wall within reach)")
    )
    grip_threshold_ma: float = field(
        metadata=spec("mean current above which it grips", low=0.0, low_open=True)
    )
    release_ma: float = field(metadata=spec("mean current below which a grip let go", low=0.0))
    hold_depth_deg: float | None = field(
        default=None,
        metadata=spec("press depth at which the holding current was measured", low=0.0),
    )

    def _check(self) -> None:
        _finite_floats(self)
        if not self.release_ma < self.grip_threshold_ma:
            raise KeyPathError(
                ("release_ma",),
                f"must be below grip_threshold_ma ({self.grip_threshold_ma:g} mA), "
                f"got {self.release_ma:g}",
            )


@dataclass(frozen=True)
class Profile(Section):
    """The whole profile (see the module docstring)."""

    version: int = field(metadata=spec("the profile format's version"))
    created_at: str = field(metadata=spec("when it was written: ISO 8601, UTC"))
    robot: RobotIdentity = field(metadata=spec("the robot it was measured on"))
    line: LineInfo = field(metadata=spec("the line it was measured on"))
    servos: tuple[ServoProfile, ...] = field(metadata=spec("every servo, segment by segment"))
    stall_current_ma: float = field(
        metadata=spec("the servos' stall current (datasheet)", low=0.0, low_open=True)
    )
    grip_fraction: float = field(
        metadata=spec(
            "the grip current as a fraction of the stall current", low=0.0, high=1.0, low_open=True
        )
    )
    zero_calibrated: bool = field(metadata=spec("signs and offsets measured"))
    press_calibrated: bool = field(metadata=spec("currents and contacts measured"))
    segments: tuple[SegmentProfile, ...] = field(
        default=(), metadata=spec("every segment (empty until the press calibration)")
    )
    notes: tuple[str, ...] = field(
        default=(), metadata=spec("what the calibration noticed (a person should read them)")
    )
    _servo_index: dict[int, ServoProfile] = field(
        default_factory=dict, init=False, repr=False, compare=False, metadata={"internal": True}
    )

    def _check(self) -> None:
        _finite_floats(self)
        if _parse_time(self.created_at) is None:
            raise KeyPathError(
                ("created_at",),
                f"expected an ISO 8601 time with its zone, got {show(self.created_at)}",
            )
        ids = [sid for group in self.robot.servo_ids for sid in group]
        listed = [s.servo_id for s in self.servos]
        if sorted(listed) != sorted(ids) or len(set(listed)) != len(listed):
            raise KeyPathError(
                ("servos",),
                f"expected one entry per servo of robot.servo_ids ({_ids(ids)}), "
                f"got servos {_ids(listed)}",
            )
        if self.segments:
            indices = [s.index for s in self.segments]
            if indices != list(range(self.robot.segments)):
                raise KeyPathError(
                    ("segments",),
                    f"expected segments 0..{self.robot.segments - 1} in order, got {show(indices)}",
                )
        if self.press_calibrated and not self.segments:
            raise KeyPathError(("segments",), "press_calibrated is true but no segment is given")
        object.__setattr__(self, "_servo_index", {s.servo_id: s for s in self.servos})

    # ------------------------------------------------------------------------- the robot

    def same_robot(self, servo_ids: Sequence[Sequence[int]]) -> str | None:
        """None if the profile is of a robot with these servo IDs per segment, else why not."""
        wanted = tuple(tuple(int(s) for s in group) for group in servo_ids)
        if len(wanted) != self.robot.segments:
            return (
                f"it is of a robot of {self.robot.segments} segments, the config's has "
                f"{len(wanted)}"
            )
        for k, (mine, theirs) in enumerate(zip(self.robot.servo_ids, wanted, strict=True)):
            if tuple(mine) != theirs:
                return (
                    f"its segment {k} has servo IDs {list(mine)}, the config's has {list(theirs)}"
                )
        return None

    def servo(self, servo_id: int) -> ServoProfile:
        try:
            return self._servo_index[servo_id]
        except KeyError:
            raise ProfileError(f"the profile has no servo {servo_id}") from None

    def segment(self, index: int) -> SegmentProfile:
        self._need_press()
        if not 0 <= index < len(self.segments):
            raise ProfileError(f"the profile has no segment {index}")
        return self.segments[index]

    @property
    def signs(self) -> dict[int, int]:
        """Per servo ID its measured sign."""
        return {s.servo_id: s.sign for s in self.servos}

    @property
    def offsets_deg(self) -> dict[int, float]:
        """Per servo ID its measured offset (servo degrees with the links straight)."""
        return {s.servo_id: s.offset_deg for s in self.servos}

    def servo_map(self, config_map: ServoMap) -> ServoMap:
        """``config_map`` (the config's servos and angle limits) with the profile's signs and
        offsets; ProfileError if the profile is of another robot or has no zero calibration."""
        if not self.zero_calibrated:
            raise ProfileError(f"the profile has no zero calibration: {_RUN}")
        problem = self.same_robot(config_map.ids)
        if problem is not None:
            raise ProfileError(f"the profile is of another robot: {problem}: {_RUN}")
        return ServoMap(config_map.ids, self.signs, self.offsets_deg, config_map.limits_deg)

    # ------------------------------------------------------------------------- currents

    def _need_press(self) -> None:
        if not self.press_calibrated:
            raise ProfileError(f"the profile has no press calibration: {_RUN_PRESS}")

    @property
    def grip_current_ma(self) -> float:
        """The current a grip presses to (per servo): ``grip_fraction`` of the stall current."""
        return self.grip_fraction * self.stall_current_ma

    def _robot_slope(self) -> float | None:
        slopes = [s.press_ma_per_deg for s in self.servos if s.press_ma_per_deg is not None]
        return statistics.median(slopes) if slopes else None

    def expected_load_ma(
        self, servo_id: int, depth_deg: float, *, max_torque_pct: float = 100.0
    ) -> float | None:
        """The load current (mA above its idle) servo ``servo_id`` should draw pressing
        ``depth_deg`` segment degrees past the contact: its measured curve, interpolated from
        zero; beyond the curve, its slope; capped at what ``max_torque_pct`` of the stall current
        allows. A servo whose segment found no wall follows the robot's median slope; None when
        no servo of the robot met a wall."""
        self._need_press()
        servo = self.servo(servo_id)
        load = servo.load_ma(depth_deg)
        if load is None:
            slope = self._robot_slope()
            if slope is None:
                return None
            load = max(depth_deg, 0.0) * slope
        idle = servo.idle_ma or 0.0
        cap = max(max_torque_pct / 100.0 * self.stall_current_ma - idle, 0.0)
        return min(load, cap)

    def expected_current_ma(
        self, servo_id: int, depth_deg: float, *, max_torque_pct: float = 100.0
    ) -> float | None:
        """The current (idle included) of :meth:`expected_load_ma`."""
        load = self.expected_load_ma(servo_id, depth_deg, max_torque_pct=max_torque_pct)
        if load is None:
            return None
        return (self.servo(servo_id).idle_ma or 0.0) + load

    def contact_deg(self, segment: int) -> float | None:
        """The angle at which the segment met the wall when calibrated (None: no wall within
        its reach then)."""
        return self.segment(segment).contact_deg

    def grip_threshold_ma(self, segment: int) -> float:
        """The segment's mean current above which it grips."""
        return self.segment(segment).grip_threshold_ma

    def release_ma(self, segment: int) -> float:
        """The segment's mean current below which a grip has let go."""
        return self.segment(segment).release_ma

    def grip_depth_deg(self, segment: int, servo_ids: Sequence[int]) -> float | None:
        """The press depth (segment degrees past contact) at which the mean expected current of
        ``servo_ids`` (the segment's servos) reaches the grip current; None without a curve."""
        self.segment(segment)
        target = self.grip_current_ma

        def mean_ma(depth: float) -> float | None:
            values = [self.expected_current_ma(sid, depth) for sid in servo_ids]
            known = [v for v in values if v is not None]
            return sum(known) / len(known) if known else None

        top = mean_ma(180.0)
        if top is None or top < target:
            return None if top is None else 180.0
        low, high = 0.0, 180.0
        for _ in range(40):
            mid = (low + high) / 2.0
            current = mean_ma(mid)
            if current is not None and current >= target:
                high = mid
            else:
                low = mid
        return high

    # ------------------------------------------------------------------------- showing it

    def as_dict(self) -> dict[str, Any]:
        """The profile as plain JSON-able data (the file's keys)."""
        data: dict[str, Any] = as_plain(self)
        return data

    def text(self, now: dt.datetime | None = None) -> str:
        """The profile as a person reads it: what it is, how old, and a table per segment."""
        age = profile_age_s(self, now)
        lines = [
            f"profile version {self.version}, written {self.created_at} ({_age_text(age)} ago), "
            f"on {self.line.port} at {self.line.baud} baud"
            + (", echoing adapter" if self.line.echo else ""),
            f"zero calibration: {'yes' if self.zero_calibrated else 'no'}; press calibration: "
            f"{'yes' if self.press_calibrated else 'no: ' + _RUN_PRESS}",
            f"grip current {self.grip_current_ma:.0f} mA ({self.grip_fraction:g} of the "
            f"{self.stall_current_ma:.0f} mA stall current)",
        ]
        if self.segments:
            lines.append("")
            lines.append("segment  contact deg  grip above mA  release below mA  hold depth deg")
            for seg in self.segments:
                contact = "no wall" if seg.contact_deg is None else f"{seg.contact_deg:.1f}"
                depth = "-" if seg.hold_depth_deg is None else f"{seg.hold_depth_deg:.1f}"
                lines.append(
                    f"{seg.index:>7}  {contact:>11}  {seg.grip_threshold_ma:>13.0f}  "
                    f"{seg.release_ma:>16.0f}  {depth:>14}"
                )
        lines.append("")
        lines.append(
            "servo  segment  sign  offset deg  idle mA  moving mA  hold mA  contact deg  mA/deg"
        )
        segment_of = {sid: k for k, group in enumerate(self.robot.servo_ids) for sid in group}

        def num(value: float | None, digits: int) -> str:
            return "-" if value is None else f"{value:.{digits}f}"

        for s in self.servos:
            lines.append(
                f"{s.servo_id:>5}  {segment_of.get(s.servo_id, -1):>7}  {s.sign:>+4d}  "
                f"{s.offset_deg:>10.2f}  {num(s.idle_ma, 0):>7}  {num(s.moving_ma, 0):>9}  "
                f"{num(s.hold_ma, 0):>7}  {num(s.contact_deg, 1):>11}  "
                f"{num(s.press_ma_per_deg, 1):>6}"
            )
        for note in self.notes:
            lines.append(f"note: {note}")
        return "\n".join(lines)


def _ids(ids: Sequence[int]) -> str:
    return ", ".join(map(str, sorted(ids))) or "none"


def _age_text(age_s: float) -> str:
    if age_s < 120:
        return f"{age_s:.0f} s"
    if age_s < 7200:
        return f"{age_s / 60:.0f} min"
    if age_s < 172800:
        return f"{age_s / 3600:.0f} h"
    return f"{age_s / 86400:.0f} days"


def profile_age_s(profile: Profile, now: dt.datetime | None = None) -> float:
    """Seconds since the profile was written (``now``: default the present time)."""
    written = _parse_time(profile.created_at)
    assert written is not None  # checked when the profile was made
    now = now if now is not None else dt.datetime.now(dt.UTC)
    return (now - written).total_seconds()


# ---------------------------------------------------------------------------------------------
# The file


def _header(profile: Profile) -> str:
    made = []
    if profile.zero_calibrated:
        made.append("`wormctl calibrate zero`")
    if profile.press_calibrated:
        made.append("`wormctl calibrate press`")
    what = " and ".join(made) or "commissioning"
    return (
        f"# wormd calibration profile, version {profile.version}, written by wormd {VERSION}\n"
        f"# ({what}) at {profile.created_at}\n"
        f"# on {profile.line.port}.\n"
        "# Every number below was measured on this robot (the stall current is the datasheet's).\n"
        "# Do not edit it by hand: run the calibration again. Angles are degrees (servo degrees\n"
        "# for offset_deg, segment degrees for the rest), currents mA; press_curve lists\n"
        "# [press depth past contact, load current above idle].\n"
    )


class _Dumper(yaml.SafeDumper):
    """Block mappings, with short lists of numbers (a curve point, a segment's IDs) inline."""


def _represent_list(dumper: yaml.SafeDumper, data: list[Any]) -> yaml.Node:
    flow = all(not isinstance(item, dict) for item in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_Dumper.add_representer(list, _represent_list)


def render_profile(profile: Profile) -> str:
    """The profile's file text: the header comment, then the YAML."""
    data = profile.as_dict()
    body = yaml.dump(data, Dumper=_Dumper, sort_keys=False, allow_unicode=True, width=100)
    return _header(profile) + body


def save_profile(path: str | os.PathLike[str], profile: Profile) -> None:
    """Write the profile atomically: a temporary file beside it (mode 0640), fsync, rename over
    ``path``, fsync of the directory. Raises ProfileError if it cannot be written."""
    target = Path(path)
    text = render_profile(profile)
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, PROFILE_MODE)
        try:
            os.fchmod(fd, PROFILE_MODE)  # whatever the umask
            data = text.encode("utf-8")
            written = 0
            while written < len(data):
                written += os.write(fd, data[written:])
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, target)
        with contextlib.suppress(OSError):  # a directory that cannot be opened: renamed anyway
            dir_fd = os.open(target.parent, os.O_RDONLY | os.O_CLOEXEC)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise ProfileError(
            f"cannot write the profile {target}: {exc.strerror or exc} "
            "(is the state directory writable by wormd?)"
        ) from None


def profile_from_mapping(data: object, source: str = "profile", text: str | None = None) -> Profile:
    """A profile from parsed YAML; ProfileError naming ``source`` and the key if it is not one."""
    if not isinstance(data, Mapping):
        raise ProfileError(
            f"{source}: not a profile (expected a mapping, got {show(data)}): {_RUN}"
        )
    version = data.get("version")
    if version != PROFILE_VERSION:
        raise ProfileError(
            f"{source}: profile version {show(version)}, but this wormd reads version "
            f"{PROFILE_VERSION}: {_RUN}"
        )
    try:
        _check_required(Profile, data, ())
        profile: Profile = load_dataclass(Profile, data)
    except KeyPathError as exc:
        line = line_of(text, exc.parts) if text is not None and exc.parts else None
        where = f"{source}:{line}" if line is not None else source
        key = dotted(exc.parts)
        problem = f"unknown key {key} ({exc.message})" if exc.unknown else f"{key}: {exc.message}"
        raise ProfileError(f"{where}: {problem}: {_RUN}") from None
    return profile


def _check_required(cls: type, data: object, parts: tuple[str | int, ...]) -> None:
    """KeyPathError naming the first key a record needs and ``data`` lacks (the loader would
    only say that a constructor missed an argument)."""
    if not isinstance(data, Mapping):
        return  # the loader says what is wrong with it
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if not f.init or f.metadata.get("internal"):
            continue
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if f.name not in data:
            if required:
                raise KeyPathError((*parts, f.name), "missing (this key is required)")
            continue
        tp = hints[f.name]
        value = data[f.name]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            _check_required(tp, value, (*parts, f.name))
        elif typing.get_origin(tp) is tuple and isinstance(value, list):
            (inner, *_rest) = typing.get_args(tp)
            if isinstance(inner, type) and dataclasses.is_dataclass(inner):
                for i, item in enumerate(value):
                    _check_required(inner, item, (*parts, f.name, i))


def load_profile(
    path: str | os.PathLike[str], servo_ids: Sequence[Sequence[int]] | None = None
) -> Profile:
    """Read the profile at ``path``; with ``servo_ids`` (the config's, per segment) it must be of
    that robot. Every problem is a ProfileError naming the file and what to run."""
    name = os.fspath(path)
    try:
        raw = Path(name).read_bytes()
    except FileNotFoundError:
        raise ProfileError(f"no profile at {name}: {_RUN}") from None
    except IsADirectoryError:
        raise ProfileError(f"{name} is a directory, not a profile: {_RUN}") from None
    except OSError as exc:
        raise ProfileError(f"cannot read the profile {name}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
        data = yaml.load(text, Loader=YamlLoader)
    except UnicodeDecodeError as exc:
        raise ProfileError(f"{name}: corrupt (not UTF-8 text: {exc.reason}): {_RUN}") from None
    except (yaml.YAMLError, ValueError, RecursionError) as exc:
        detail = " ".join(str(exc).split())
        raise ProfileError(f"{name}: corrupt (invalid YAML: {detail}): {_RUN}") from None
    profile = profile_from_mapping(data, name, text)
    if servo_ids is not None:
        problem = profile.same_robot(servo_ids)
        if problem is not None:
            raise ProfileError(f"{name} is the profile of another robot: {problem}: {_RUN}")
    return profile
