"""Fault injection: every fault kind's visible effect on the wire, and scenario files."""

from __future__ import annotations

import math
import statistics
import textwrap
from pathlib import Path

import pytest

from sim.clock import ManualClock
from sim.faults import (
    Fault,
    FaultKind,
    check_targets,
    fault_from_dict,
    load_scenario,
    parse_scenario,
)
from sim.robot import SimRobot
from wormcore import protocol as p
from wormcore.errors import ConfigError, ProtocolError
from wormcore.layout import DEFAULT_CALIBRATION
from wormcore.params import RobotParams

READ_PRESENT = p.read_block


def make_robot(n_segments: int = 2, **kwargs) -> tuple[SimRobot, ManualClock]:
    clock = ManualClock()
    return SimRobot(RobotParams(n_segments=n_segments), clock=clock, **kwargs), clock


def torque_on(robot: SimRobot) -> None:
    robot.handle(p.write_register(p.BROADCAST_ID, "torque_enable", p.TorqueMode.ON))


def drive(robot: SimRobot, clock: ManualClock, angles: dict[int, float], seconds: float) -> None:
    goals = {
        robot.servo_ids[k][slot]: c.servo_deg(angle)
        for k, angle in angles.items()
        for slot, c in enumerate(DEFAULT_CALIBRATION)
    }
    robot.handle(p.goal_positions(goals))
    clock.advance(seconds)
    robot.advance_to(clock.now())


def read(robot: SimRobot, servo_id: int) -> bytes:
    return robot.handle(p.read_block(servo_id, p.ReplySelect.PRESENT))


def present(robot: SimRobot, servo_id: int) -> p.PresentState:
    return p.decode_present(p.decode_reply(read(robot, servo_id)))


# ---------------------------------------------------------------------------------------------
# Each kind, seen through the protocol


def test_dead_servo_gives_no_reply_and_does_not_move():
    robot, clock = make_robot()
    torque_on(robot)
    robot.inject(Fault(FaultKind.DEAD, servo=3))
    drive(robot, clock, {0: 40.0}, 0.5)
    assert read(robot, 3) == b""
    assert robot.servo(3).setpoint_deg == robot.servo(3).position_deg  # it drives nothing
    assert robot.servo(3).current_ma == 0.0
    assert present(robot, 1).position_deg == pytest.approx(20.0)  # the others carry on
    assert robot.clear(servo_id=3) == 1
    assert p.decode_reply(read(robot, 3)).servo_id == 3


def test_dead_segment_from_a_time():
    robot, clock = make_robot()
    robot.inject(Fault(FaultKind.DEAD, segment=1, at_s=5.0))
    assert [f.kind for f in robot.pending_faults()] == [FaultKind.DEAD]
    clock.set(4.99)
    assert all(read(robot, i) for i in (5, 6, 7, 8))
    assert robot.active_faults() == []
    clock.set(5.0)
    assert [read(robot, i) for i in (5, 6, 7, 8)] == [b""] * 4
    assert read(robot, 4) != b""
    assert len(robot.active_faults()) == 1


def test_a_timed_fault_clears_itself_on_the_robots_clock():
    robot, clock = make_robot()
    assert robot.inject(Fault(FaultKind.DEAD, servo=2, duration_s=0.25)) == 0.0  # from now
    assert robot.inject(Fault(FaultKind.DEAD, segment=1, at_s=1.0, duration_s=0.5)) == 1.0
    timeline = []
    for t_s in (0.0, 0.24, 0.25, 0.99, 1.0, 1.49, 1.5, 9.0):
        clock.set(t_s)
        timeline.append((t_s, read(robot, 2) == b"", read(robot, 5) == b""))
    assert timeline == [
        (0.0, True, False),
        (0.24, True, False),
        (0.25, False, False),  # servo 2's quarter of a second is over
        (0.99, False, False),
        (1.0, False, True),  # segment 1 from 1 s ...
        (1.49, False, True),
        (1.5, False, False),  # ... for half a second
        (9.0, False, False),
    ]
    assert robot.active_faults() == [] and robot.pending_faults() == []


def test_a_timed_fault_injected_later_counts_from_then():
    robot, clock = make_robot()
    clock.set(3.0)
    read(robot, 1)
    assert robot.inject(Fault(FaultKind.DEAD, servo=1, duration_s=2.0)) == 3.0
    clock.set(4.99)
    assert read(robot, 1) == b""
    clock.set(5.0)
    assert read(robot, 1) != b""


def test_a_timed_fault_ends_at_the_same_tick_however_the_clock_is_read():
    """Servo 5 stuck from 20 ms for 50 ms while its segment opens (its move takes 85 ms): read in
    fine steps, coarse steps or only at the sampling times, its path is the same."""
    samples_s = (0.05, 0.065, 0.075, 0.5)  # stuck, still stuck, free again, there

    def path(times_s: list[float], stuck: bool = True) -> list[float]:
        robot, clock = make_robot()
        torque_on(robot)
        if stuck:
            robot.inject(Fault(FaultKind.STUCK, servo=5, at_s=0.02, duration_s=0.05))
        goals = zip(robot.servo_ids[1], DEFAULT_CALIBRATION, strict=True)
        robot.handle(p.goal_positions({sid: c.servo_deg(60.0) for sid, c in goals}))
        seen = []
        for t_s in times_s:
            clock.set(t_s)
            robot.advance_to(t_s)
            if any(math.isclose(t_s, x) for x in samples_s):
                seen.append(robot.servo(5).position_deg)
        assert robot.active_faults() == []
        return seen

    fine = path([i / 1000 for i in range(1, 501)])
    coarse = path(sorted({i / 30 for i in range(1, 16)} | set(samples_s)))
    jumps = path(list(samples_s))
    assert len(fine) == len(coarse) == len(jumps) == len(samples_s)
    assert fine == pytest.approx(coarse, abs=1e-9) and fine == pytest.approx(jumps, abs=1e-9)
    # and it did act: held back while stuck, then on its way again and there in the end
    free = path(list(samples_s), stuck=False)
    assert 0.0 < fine[0] == fine[1] < free[1] - 5.0
    assert fine[2] > fine[1] + 5.0
    assert fine[3] == free[3] == pytest.approx(30.0)


def test_a_timed_fault_on_a_resting_robot_ends_on_time_in_one_jump():
    """At rest the robot integrates many ticks at once; a timed fault still ends on its tick."""
    temperatures = []
    for step_s, duration_s in ((0.005, 2.0), (30.0, 2.0), (30.0, None)):
        robot, clock = make_robot()
        torque_on(robot)
        robot.inject(
            Fault(FaultKind.OVERHEATING, servo=3, at_s=1.0, value=2.0, duration_s=duration_s)
        )
        for _ in range(round(30.0 / step_s)):
            clock.advance(step_s)
            robot.advance_to(clock.now())
        temperatures.append(robot.servo(3).temperature_c)
    fine, jump, for_good = temperatures
    assert jump == pytest.approx(fine, abs=1e-6)
    assert for_good > fine + 1.0  # two seconds of the extra heat, not thirty


def test_stuck_servo_stays_put_and_loads_up_when_commanded_away():
    robot, clock = make_robot()
    torque_on(robot)
    robot.inject(Fault(FaultKind.STUCK, servo=5))
    before = present(robot, 5)
    assert robot.faults_showing() == {}  # stuck, but asked to stay where it is: it looks healthy
    drive(robot, clock, {1: 40.0}, 0.5)
    assert robot.faults_showing() == {"stuck_away": [5]}
    after = present(robot, 5)
    assert after.position_deg == before.position_deg == 0.0
    assert before.current_ma == robot.params.servo.idle_current_ma
    assert after.current_ma > 1000.0  # its position loop fights the lock
    assert present(robot, 6).position_deg < 0.0  # the others still move


def test_broken_link_moves_freely_without_load_or_grip():
    robot, clock = make_robot()
    torque_on(robot)
    robot.inject(Fault(FaultKind.BROKEN_LINK, segment=1))
    drive(robot, clock, {0: 100.0, 1: 100.0}, 0.5)
    spec = robot.params.servo
    healthy = present(robot, 1)
    assert healthy.current_ma > 1000.0  # segment 0 presses on the wall
    for servo_id in (5, 6, 7, 8):
        state = present(robot, servo_id)
        assert abs(state.position_deg) == pytest.approx(50.0)  # past the wall: nothing stops it
        assert state.current_ma == spec.idle_current_ma  # no load
    # No grip: the segment keeps its angle (limp) and never stops at the wall's contact angle.
    assert robot.segment_angles_deg[1] == 0.0
    assert robot.segment_angles_deg[0] == pytest.approx(73.74, abs=0.01)


def test_weak_servos_draw_less_at_the_wall_and_slip():
    robot, clock = make_robot()
    torque_on(robot)
    robot.inject(Fault(FaultKind.WEAK, segment=1, value=0.3))
    drive(robot, clock, {0: 100.0, 1: 100.0}, 0.5)
    healthy = present(robot, 1).current_ma
    weak = present(robot, 5).current_ma
    spec = robot.params.servo
    assert weak == pytest.approx(
        spec.idle_current_ma + 0.3 * (spec.stall_current_ma - spec.idle_current_ma), abs=2
    )
    assert weak < 0.5 * healthy
    # Grips slip: with the tail weakly anchored, elongating the head pushes the tail back.
    strong, clock_s = make_robot(3)
    slipping, clock_w = make_robot(3)
    slipping.inject(Fault(FaultKind.WEAK, segment=0, value=0.05))
    for robot_, clock_ in ((strong, clock_s), (slipping, clock_w)):
        torque_on(robot_)
        drive(robot_, clock_, {0: 100.0, 1: 100.0, 2: 100.0}, 0.5)
        drive(robot_, clock_, {1: 0.0}, 0.5)  # the centre elongates between tail and head
    assert strong.true_position_mm > slipping.true_position_mm + 1.0


def test_noisy_current_spreads_the_readings():
    robot, _ = make_robot(seed=5)
    robot.inject(Fault(FaultKind.NOISY_CURRENT, servo=7, value=30.0))
    noisy = [present(robot, 7).current_ma for _ in range(300)]
    clean = [present(robot, 6).current_ma for _ in range(300)]
    assert 24.0 < statistics.stdev(noisy) < 36.0
    assert statistics.stdev(clean) == 0.0
    again, _ = make_robot(seed=5)
    again.inject(Fault(FaultKind.NOISY_CURRENT, servo=7, value=30.0))
    assert [present(again, 7).current_ma for _ in range(300)] == noisy  # seeded


def test_intermittent_drops_about_that_fraction():
    robot, _ = make_robot(seed=1)
    robot.inject(Fault(FaultKind.INTERMITTENT, servo=2, value=0.3))
    answered = sum(1 for _ in range(1000) if read(robot, 2))
    assert 0.25 < 1 - answered / 1000 < 0.35
    state = robot.servo_states()[1]
    assert state.replies_dropped == 1000 - answered
    assert state.replies_sent == answered
    assert all(read(robot, 1) for _ in range(50))


def test_slow_reply_arrives_late():
    robot, clock = make_robot()
    robot.inject(Fault(FaultKind.SLOW, servo=1, value=0.02))
    assert read(robot, 1) == b""
    assert robot.next_delivery_s() == pytest.approx(0.02)
    clock.advance(0.019)
    assert robot.poll() == b""
    clock.advance(0.002)
    assert p.decode_reply(robot.poll()).servo_id == 1
    # With wire time, the delay adds to the modelled line time.
    timed, _ = make_robot(wire_time=True)
    timed.inject(Fault(FaultKind.SLOW, servo=1, value=0.02))
    ((delay, _reply),) = timed.process(p.read_block(1, p.ReplySelect.PRESENT))
    assert delay == pytest.approx(timed.pending_reply_time(26, 8) + 0.02)


def test_overheating_raises_the_alarm_then_cuts_out():
    robot, clock = make_robot(1)
    torque_on(robot)
    robot.inject(Fault(FaultKind.OVERHEATING, servo=2, value=40.0))
    seen: list[int] = []
    for _ in range(400):
        clock.advance(0.5)
        reply = p.decode_reply(read(robot, 2))
        if not seen or seen[-1] != reply.flags:
            seen.append(reply.flags)
        if reply.flags & p.ReplyFlag.TEMPERATURE_ERROR:
            break
    assert seen == [0x00, 0x20, 0xA0]
    assert robot.faults_showing() == {"cut_out": [2]}
    fields = p.decode_reply(robot.handle(p.read_block(2, p.ReplySelect.RAM))).fields()
    assert fields["torque_enable"] == p.TorqueMode.OFF
    assert fields["present_temperature"] >= 80
    assert p.decode_reply(read(robot, 1)).flags == 0  # only that servo


def test_line_corrupt_changes_bytes_and_breaks_checksums():
    robot, _ = make_robot(seed=2)
    clean = read(robot, 1)
    robot.inject(Fault(FaultKind.LINE_CORRUPT, value=0.05))
    replies = [read(robot, 1) for _ in range(200)]
    assert all(len(r) == len(clean) for r in replies)
    damaged = [r for r in replies if r != clean]
    assert 0.5 < len(damaged) / len(replies) < 0.95  # 1 - 0.95^26 = 74 % of replies
    for reply in damaged:
        with pytest.raises(ProtocolError):
            p.decode_reply(reply)
    robot.clear(line=True)
    assert p.decode_reply(read(robot, 1)).servo_id == 1


def test_line_drop_loses_bytes():
    robot, _ = make_robot(seed=4)
    robot.inject(Fault(FaultKind.LINE_DROP, value=0.1))
    total = sum(len(read(robot, 1)) for _ in range(200))
    assert 0.85 < total / (200 * 26) < 0.95


def test_clear_all_and_per_segment():
    robot, _ = make_robot()
    robot.inject(Fault(FaultKind.DEAD, segment=0))
    robot.inject(Fault(FaultKind.DEAD, servo=6))
    robot.inject(Fault(FaultKind.LINE_DROP, value=1.0))
    assert read(robot, 7) == b""  # the line eats everything
    assert robot.clear(line=True) == 1
    assert read(robot, 1) == b""
    assert robot.clear(segment=1) == 1
    assert read(robot, 6) != b""
    assert robot.clear(servo_id=2) == 1  # servo 2 is affected by the segment 0 fault
    assert all(read(robot, i) for i in range(1, 9))
    robot.inject(Fault(FaultKind.DEAD, servo=1))
    robot.inject(Fault(FaultKind.SLOW, servo=2, value=1.0, at_s=100.0))
    assert robot.clear() == 2


def test_inject_checks_the_target():
    robot, _ = make_robot()
    with pytest.raises(ValueError, match="no servo with ID 99"):
        robot.inject(Fault(FaultKind.DEAD, servo=99))
    with pytest.raises(ValueError, match="no segment 2"):
        robot.inject(Fault(FaultKind.STUCK, segment=2))


# ---------------------------------------------------------------------------------------------
# The Fault record and scenario files


def test_fault_record_checks_itself():
    with pytest.raises(ValueError, match="sigma_ma"):
        Fault(FaultKind.NOISY_CURRENT, servo=1)
    with pytest.raises(ValueError, match="not both"):
        Fault(FaultKind.DEAD, servo=1, segment=0)
    with pytest.raises(ValueError, match="whole line"):
        Fault(FaultKind.LINE_DROP, servo=1, value=0.1)
    with pytest.raises(ValueError, match="takes no parameter"):
        Fault(FaultKind.DEAD, servo=1, value=3.0)
    with pytest.raises(ValueError, match="unknown fault kind"):
        Fault("melted", servo=1)  # type: ignore[arg-type]
    fault = Fault("weak", segment=2, value=0.5)  # type: ignore[arg-type]
    assert fault.kind is FaultKind.WEAK
    assert fault.factor == 0.5
    with pytest.raises(AttributeError):
        _ = fault.sigma_ma
    assert fault.describe() == "weak on segment 2 (factor=0.5)"
    timed = Fault(FaultKind.DEAD, servo=3, at_s=2, duration_s=5)
    assert timed.duration_s == 5.0 and isinstance(timed.duration_s, float)
    assert timed.describe() == "dead on servo 3 from 2 s for 5 s"
    for bad in (0, -1.0, math.inf, math.nan, "5", True):
        with pytest.raises(ValueError, match="duration_s: expected a duration in seconds > 0"):
            Fault(FaultKind.DEAD, servo=3, duration_s=bad)  # type: ignore[arg-type]


def test_duration_s_in_a_scenario_round_trips():
    faults = parse_scenario(
        {
            "faults": [
                {"kind": "intermittent", "servo": 10, "fraction": 0.3, "at_s": 2, "duration_s": 5},
                {"kind": "line_drop", "probability": 0.1, "duration_s": 0.5},
            ]
        }
    )
    assert faults == [
        Fault(FaultKind.INTERMITTENT, servo=10, at_s=2.0, value=0.3, duration_s=5.0),
        Fault(FaultKind.LINE_DROP, value=0.1, duration_s=0.5),
    ]
    assert faults[0].to_dict() == {
        "kind": "intermittent",
        "servo": 10,
        "at_s": 2.0,
        "fraction": 0.3,
        "duration_s": 5.0,
    }
    assert [fault_from_dict(f.to_dict()) for f in faults] == faults


def test_scenario_example(tmp_path: Path):
    path = tmp_path / "scenario.yaml"
    path.write_text(
        textwrap.dedent(
            """
            faults:
              - {kind: dead, segment: 2, at_s: 5.0}
              - {kind: noisy_current, servo: 7, sigma_ma: 30}
              - {kind: line_corrupt, probability: 0.01}
            """
        )
    )
    faults = load_scenario(path)
    assert faults == [
        Fault(FaultKind.DEAD, segment=2, at_s=5.0),
        Fault(FaultKind.NOISY_CURRENT, servo=7, value=30.0),
        Fault(FaultKind.LINE_CORRUPT, value=0.01),
    ]
    assert [fault_from_dict(f.to_dict()) for f in faults] == faults
    check_targets(faults, 6, range(1, 25))


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"kind": "melted", "servo": 1}, "faults[1].kind: unknown fault kind 'melted'"),
        ({"servo": 1}, "faults[1].kind: missing"),
        ({"kind": "dead", "servo": 1, "colour": "red"}, "faults[1].colour: unknown key"),
        ({"kind": "dead", "servo": 1, "sigma_ma": 3}, "faults[1].sigma_ma: unknown key"),
        (
            {"kind": "noisy_current", "servo": 7, "sigma_ma": "x"},
            "faults[1].sigma_ma: expected a number >= 0, got 'x'",
        ),
        ({"kind": "noisy_current", "servo": 7}, "faults[1].sigma_ma: missing"),
        (
            {"kind": "intermittent", "servo": 7, "fraction": 1.5},
            "faults[1].fraction: expected a number in 0..1, got 1.5",
        ),
        ({"kind": "weak", "servo": 7, "factor": True}, "faults[1].factor: expected a number"),
        ({"kind": "dead", "servo": 1, "segment": 0}, "faults[1]: give either servo or segment"),
        ({"kind": "dead"}, "faults[1]: a 'dead' fault needs a target"),
        ({"kind": "dead", "servo": 0}, "faults[1].servo: expected a servo ID 1..127, got 0"),
        ({"kind": "dead", "segment": -1}, "faults[1].segment: expected a segment index >= 0"),
        ({"kind": "dead", "servo": 1, "at_s": "soon"}, "faults[1].at_s: expected a time"),
        (
            {"kind": "line_drop", "servo": 1, "probability": 0.1},
            "faults[1].servo: unknown key for a 'line_drop' fault",
        ),
        ({"kind": "line_drop"}, "faults[1].probability: missing"),
        (
            {"kind": "dead", "servo": 1, "duration_s": 0},
            "faults[1].duration_s: expected a duration in seconds > 0, got 0",
        ),
        (
            {"kind": "dead", "servo": 1, "duration_s": -2.5},
            "faults[1].duration_s: expected a duration in seconds > 0, got -2.5",
        ),
        (
            {"kind": "line_drop", "probability": 0.1, "duration_s": "long"},
            "faults[1].duration_s: expected a duration in seconds > 0, got 'long'",
        ),
        ({"kind": "dead", "servo": 1, "duration_s": False}, "faults[1].duration_s: expected"),
        ({"kind": "dead", "servo": 1, "for_s": 3}, "faults[1].for_s: unknown key"),
        ("dead", "faults[1]: expected a mapping"),
    ],
)
def test_scenario_validation_names_the_key(entry, message):
    document = {"faults": [{"kind": "stuck", "servo": 2}, entry]}
    with pytest.raises(ConfigError) as caught:
        parse_scenario(document)
    assert str(caught.value).startswith(message)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "expected a mapping with a 'faults' list"),
        ("faults: {kind: dead}", "faults: expected a list"),
        ("fault: []", "fault: unknown key"),
        ("faults: [\n  {kind: dead", "not valid YAML"),
    ],
)
def test_scenario_file_errors(tmp_path: Path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as caught:
        load_scenario(path)
    assert str(caught.value).startswith(f"{path}: ")
    assert message in str(caught.value)
    assert "\n" not in str(caught.value)


def test_missing_scenario_file(tmp_path: Path):
    with pytest.raises(ConfigError, match="cannot read the fault scenario"):
        load_scenario(tmp_path / "nope.yaml")


def test_empty_fault_list_is_fine():
    assert parse_scenario({"faults": []}) == []
    assert parse_scenario({"faults": None}) == []


def test_check_targets_names_the_entry():
    faults = [Fault(FaultKind.DEAD, servo=3), Fault(FaultKind.DEAD, servo=30)]
    with pytest.raises(ConfigError, match=r"faults\[1\]\.servo: no servo with ID 30"):
        check_targets(faults, 6, range(1, 25))
    with pytest.raises(ConfigError, match=r"faults\[0\]\.segment: no segment 6"):
        check_targets([Fault(FaultKind.STUCK, segment=6)], 6, range(1, 25))
