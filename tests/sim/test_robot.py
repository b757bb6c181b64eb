"""The simulated robot through its wire: motion, wall contact, currents, gaits, line behaviour."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.clock import ManualClock
from sim.robot import SimRobot
from wormcore import protocol as p
from wormcore.gaits import two_motion_gait
from wormcore.kinematics import Body, contact_angle_deg
from wormcore.layout import DEFAULT_CALIBRATION, JointCalibration, default_servo_ids
from wormcore.params import Course, RobotParams

WALL_CONTACT_DEG = 73.74  # the paper's 250 mm wall


def make_robot(n_segments: int = 6, **kwargs) -> tuple[SimRobot, ManualClock]:
    clock = ManualClock()
    return SimRobot(RobotParams(n_segments=n_segments), clock=clock, **kwargs), clock


def torque_on(robot: SimRobot) -> None:
    assert robot.handle(p.write_register(p.BROADCAST_ID, "torque_enable", p.TorqueMode.ON)) == b""


def segment_goals(robot: SimRobot, angles: dict[int, float]) -> bytes:
    goals = {
        robot.servo_ids[k][slot]: calibration.servo_deg(angle)
        for k, angle in angles.items()
        for slot, calibration in enumerate(DEFAULT_CALIBRATION)
    }
    return p.goal_positions(goals)


def drive(robot: SimRobot, clock: ManualClock, angles: dict[int, float], seconds: float) -> None:
    assert robot.handle(segment_goals(robot, angles)) == b""
    clock.advance(seconds)
    robot.advance_to(clock.now())


def present(robot: SimRobot, servo_id: int) -> p.PresentState:
    reply = p.decode_reply(robot.handle(p.read_block(servo_id, p.ReplySelect.PRESENT)))
    assert reply.servo_id == servo_id
    return p.decode_present(reply)


def test_default_ids_and_calibration():
    assert default_servo_ids(2) == ((1, 2, 3, 4), (5, 6, 7, 8))
    assert [c.sign for c in DEFAULT_CALIBRATION] == [1, -1, -1, 1]
    assert [c.offset_deg for c in DEFAULT_CALIBRATION] == [0.0] * 4
    assert DEFAULT_CALIBRATION[1].servo_deg(40.0) == -20.0
    assert DEFAULT_CALIBRATION[1].segment_deg(-20.0) == 40.0


def test_segment_reaches_40_degrees():
    robot, clock = make_robot()
    torque_on(robot)
    drive(robot, clock, {2: 40.0}, 0.5)
    for slot, servo_id in enumerate(robot.servo_ids[2]):
        expected = DEFAULT_CALIBRATION[slot].servo_deg(40.0)
        assert present(robot, servo_id).position_deg == pytest.approx(expected, abs=0.5)
    assert robot.segment_angles_deg[2] == pytest.approx(40.0)
    assert present(robot, 1).position_deg == 0.0  # the others stay


def test_moving_takes_the_time_the_speed_limit_says():
    robot, clock = make_robot()
    torque_on(robot)
    speed = robot.params.servo.speed_deg_per_s  # 60 deg / 0.17 s
    robot.handle(segment_goals(robot, {0: 40.0}))  # 20 servo degrees: 56.7 ms
    clock.advance(0.03)
    moving = present(robot, 1)
    assert moving.position_deg == pytest.approx(speed * 0.03, abs=0.2)
    assert moving.speed_deg_per_s == pytest.approx(speed, abs=1)
    assert moving.current_ma == pytest.approx(robot.params.servo.moving_current_ma)
    clock.advance(0.02)
    assert present(robot, 1).position_deg < 20.0  # 50 ms: not there yet
    clock.advance(0.01)
    assert present(robot, 1).position_deg == pytest.approx(20.0)


def test_segment_stops_at_the_wall_and_loads_up():
    robot, clock = make_robot()
    torque_on(robot)
    drive(robot, clock, {1: 100.0, 4: 40.0}, 0.5)
    assert robot.segment_angles_deg[1] == pytest.approx(WALL_CONTACT_DEG, abs=0.01)
    assert robot.free_angles_deg[1] == pytest.approx(100.0)
    spec = robot.params.servo
    for servo_id in robot.servo_ids[1]:
        state = present(robot, servo_id)
        assert abs(state.position_deg) == pytest.approx(WALL_CONTACT_DEG / 2, abs=0.1)
        assert state.current_ma > 5 * spec.moving_current_ma  # pressing: near stall
    for servo_id in robot.servo_ids[4]:  # free at 40 deg, arrived
        assert present(robot, servo_id).current_ma == spec.idle_current_ma


def test_two_motion_gait_walks_forward():
    robot, clock = make_robot()
    torque_on(robot)
    gait = two_motion_gait(6)
    for _ in range(4):
        for step in gait.steps:
            drive(robot, clock, dict(enumerate(step)), 0.4)
    progress_per_step = robot.true_position_mm / 8
    assert progress_per_step > 20.0
    # The servo-level model agrees with the kinematic model it is built on.
    body = Body(robot.params)
    for _ in range(4):
        for step in gait.steps:
            body.transition(step)
    assert robot.true_position_mm == pytest.approx(body.tail_x_mm, rel=0.1)


def test_long_packet_example_sets_several_goals():
    robot, _ = make_robot()
    packet = bytes.fromhex("FA AF 00 00 1E 03 03 01 64 00 02 64 00 05 F4 01 ED")
    assert robot.handle(packet) == b""
    goals = {s.servo_id: s.goal_deg for s in robot.servo_states()}
    assert goals[1] == pytest.approx(10.0)
    assert goals[2] == pytest.approx(10.0)
    assert goals[5] == pytest.approx(50.0)
    assert goals[3] == 0.0


def test_broadcast_is_never_answered():
    robot, _ = make_robot(2)
    request = p.CommandPacket(p.BROADCAST_ID, 0x09, 0x24, 1, 1, b"\x02").encode()
    assert robot.handle(request) == b""
    assert all(s.torque_mode is p.TorqueMode.BRAKE for s in robot.servo_states())


def test_several_packets_in_one_write_answer_in_order():
    robot, _ = make_robot(2)
    requests = b"".join(p.read_block(i, p.ReplySelect.PRESENT) for i in (3, 1, 7))
    replies = p.packets_in([robot.handle(requests)], "reply")
    assert [r.servo_id for r in replies] == [3, 1, 7]  # type: ignore[union-attr]


def test_split_packet_waits_for_the_rest():
    robot, _ = make_robot(1)
    request = p.read_block(2, p.ReplySelect.PRESENT)
    assert robot.handle(request[:5]) == b""
    assert p.decode_reply(robot.handle(request[5:])).servo_id == 2


def test_unknown_servo_is_silent():
    robot, _ = make_robot(1)
    assert robot.handle(p.read_block(9, p.ReplySelect.PRESENT)) == b""


def test_bad_checksum_sets_the_flag_of_that_servo():
    robot, _ = make_robot(1)
    request = bytearray(p.read_block(2, p.ReplySelect.PRESENT))
    request[-1] ^= 0xFF
    assert robot.handle(bytes(request)) == b""
    assert robot.frame_errors >= 1
    flagged = p.decode_reply(robot.handle(p.read_block(2, p.ReplySelect.PRESENT)))
    assert flagged.status == p.ReplyFlag.BAD_PACKET
    assert p.decode_reply(robot.handle(p.read_block(2, p.ReplySelect.PRESENT))).status == 0
    assert p.decode_reply(robot.handle(p.read_block(1, p.ReplySelect.PRESENT))).status == 0


def test_rewritten_id_is_answered():
    robot, _ = make_robot(1)
    robot.handle(p.write_register(3, "servo_id", 42))
    assert robot.handle(p.read_block(3, p.ReplySelect.PRESENT)) == b""
    assert p.decode_reply(robot.handle(p.read_block(42, p.ReplySelect.PRESENT))).servo_id == 42
    assert robot.servo_ids == [[1, 2, 42, 4]]


def test_echo_returns_the_request_first():
    robot, _ = make_robot(1, echo=True)
    request = p.read_block(1, p.ReplySelect.PRESENT)
    out = robot.handle(request)
    assert out[: len(request)] == request
    assert p.decode_reply(out[len(request) :]).servo_id == 1


def test_counters_per_servo():
    robot, _ = make_robot(1)
    for _ in range(3):
        robot.handle(p.read_block(1, p.ReplySelect.PRESENT))
    robot.handle(p.write_register(1, "torque_enable", 1))
    state = robot.servo_states()[0]
    assert (state.packets_received, state.replies_sent) == (4, 3)


def test_pending_reply_time():
    robot, _ = make_robot(1)
    assert robot.pending_reply_time(26, 8) == pytest.approx(34 * 10 / 115200 + 100e-6)
    assert robot.pending_reply_time(0, 80) == pytest.approx(800 / 115200)
    assert robot.pending_reply_time(1, 9, return_delay_code=2) == pytest.approx(
        100 / 115200 + 200e-6
    )


def test_wire_time_holds_the_reply_until_the_clock_gets_there():
    robot, clock = make_robot(1, wire_time=True)
    request = p.read_block(1, p.ReplySelect.PRESENT)
    assert robot.handle(request) == b""
    due = robot.next_delivery_s()
    assert due is not None
    assert due == pytest.approx(robot.pending_reply_time(26, 8))
    clock.advance(due * 0.9)
    assert robot.poll() == b""
    clock.advance(due * 0.2)
    assert p.decode_reply(robot.poll()).servo_id == 1
    assert robot.next_delivery_s() is None


def test_same_inputs_same_bytes():
    outputs = []
    for _ in range(2):
        robot, clock = make_robot(seed=3)
        torque_on(robot)
        out = bytearray()
        for step in two_motion_gait(6).steps * 2:
            robot.handle(segment_goals(robot, dict(enumerate(step))))
            for _ in range(5):
                clock.advance(0.013)
                for servo_id in (1, 6, 11, 24):
                    out += robot.handle(p.read_block(servo_id, p.ReplySelect.PRESENT))
        outputs.append(bytes(out))
    assert outputs[0] == outputs[1]


def test_resting_robot_fast_forward_matches_small_steps():
    results = []
    for step_s in (0.005, 7.0):
        robot, clock = make_robot(2)
        torque_on(robot)
        drive(robot, clock, {0: 100.0, 1: 30.0}, 0.5)
        for _ in range(round(70.0 / step_s)):
            clock.advance(step_s)
            robot.advance_to(clock.now())
        results.append([(s.temperature_c, s.position_deg) for s in robot.servo_states()])
    assert np.allclose(results[0], results[1], rtol=0, atol=1e-6)
    assert results[0][0][0] > 40.0  # the pressing segment heats up meanwhile


def test_torque_off_segment_is_limp_and_keeps_its_angle():
    robot, clock = make_robot(2)
    torque_on(robot)
    drive(robot, clock, {0: 50.0}, 0.5)
    robot.handle(p.write_register(p.BROADCAST_ID, "torque_enable", p.TorqueMode.OFF))
    drive(robot, clock, {0: 0.0}, 0.5)
    assert robot.segment_angles_deg[0] == pytest.approx(50.0)
    assert present(robot, 1).position_deg == pytest.approx(25.0)


def test_brake_holds_with_a_weak_grip():
    robot, clock = make_robot(1)
    torque_on(robot)
    drive(robot, clock, {0: 100.0}, 0.5)
    full = present(robot, 1).current_ma
    robot.handle(p.write_register(p.BROADCAST_ID, "torque_enable", p.TorqueMode.BRAKE))
    clock.advance(0.1)
    braked = present(robot, 1)
    assert braked.position_deg == pytest.approx(WALL_CONTACT_DEG / 2, abs=0.1)
    assert braked.current_ma < 0.3 * full


def test_voltage_sags_with_the_total_current():
    robot, clock = make_robot(2)
    torque_on(robot)
    idle = present(robot, 1).voltage_v
    drive(robot, clock, {0: 100.0, 1: 100.0}, 0.5)
    loaded = present(robot, 1).voltage_v
    assert idle == pytest.approx(9.6 - 0.1 * 8 * 0.045, abs=0.01)
    assert loaded < idle - 0.5


def test_narrower_wall_is_gripped_earlier():
    params = RobotParams(n_segments=1, course=Course(wall_width_mm=230.0))
    robot = SimRobot(params, clock=(clock := ManualClock()))
    torque_on(robot)
    drive(robot, clock, {0: 100.0}, 0.5)
    assert robot.segment_angles_deg[0] == pytest.approx(contact_angle_deg(230.0))


def test_custom_calibration_offsets():
    calibration = [JointCalibration(1, 10.0), JointCalibration(-1, -5.0), *DEFAULT_CALIBRATION[2:]]
    robot = SimRobot(
        RobotParams(n_segments=1), clock=(clock := ManualClock()), calibration=calibration
    )
    assert present(robot, 1).position_deg == 10.0  # at 0 deg, each servo sits at its offset
    assert present(robot, 2).position_deg == -5.0
    torque_on(robot)
    robot.handle(p.goal_positions({1: 30.0, 2: -25.0, 3: -20.0, 4: 20.0}))
    clock.advance(0.5)
    robot.advance_to(clock.now())
    assert robot.segment_angles_deg[0] == pytest.approx(40.0)
    assert present(robot, 1).current_ma == robot.params.servo.idle_current_ma


def test_constructor_checks():
    with pytest.raises(ValueError, match="2 segments"):
        SimRobot(RobotParams(n_segments=1), servo_ids=[[1, 2, 3, 4], [5, 6, 7, 8]])
    with pytest.raises(ValueError, match="used twice"):
        SimRobot(RobotParams(n_segments=2), servo_ids=[[1, 2, 3, 4], [4, 6, 7, 8]])
    with pytest.raises(ValueError, match="tick_s"):
        SimRobot(tick_s=0.0)
    custom = SimRobot(RobotParams(n_segments=1), servo_ids=[[11, 12, 13, 14]])
    assert custom.servo(13).servo_id == 13
    assert math.isclose(custom.elapsed_s, 0.0)


def test_in_lockstep_only_a_goal_write_moves_the_clock():
    # one period per control cycle, whatever else the host writes between cycles (torque on at
    # start, off for a failed segment): the host's cycle count times its period is this time
    robot = SimRobot(RobotParams(n_segments=2), lockstep_s=0.05)
    robot.handle(p.write_register(p.BROADCAST_ID, "torque_enable", p.TorqueMode.ON))
    robot.handle(p.long_write(p.REGISTER["torque_enable"].address, {1: b"\x01", 2: b"\x01"}))
    assert robot.elapsed_s == 0.0
    for cycle in range(1, 4):
        robot.handle(p.goal_positions({1: 10.0 * cycle, 2: -10.0 * cycle}))
        assert robot.elapsed_s == pytest.approx(0.05 * cycle)
    robot.handle(p.long_write(p.REGISTER["torque_enable"].address, {1: b"\x00"}))
    assert robot.elapsed_s == pytest.approx(0.15)
