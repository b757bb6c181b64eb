"""One simulated servo against PROTOCOL.md: its examples byte for byte, memory map, physics."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from sim.servo import (
    CCW_ANGLE_LIMIT_DEG,
    CW_ANGLE_LIMIT_DEG,
    MODEL_NUMBER,
    TEMPERATURE_LIMIT_C,
    SimServo,
    encode_reply,
)
from wormcore import protocol as p


def hx(text: str) -> bytes:
    return bytes.fromhex(text)


def send(servo: SimServo, request: str | bytes, now_s: float = 0.0) -> bytes:
    packet = p.decode_command(hx(request) if isinstance(request, str) else request)
    assert isinstance(packet, p.CommandPacket)
    return servo.handle(packet, now_s)


def read_present(servo: SimServo, now_s: float = 0.0) -> p.PresentState:
    return p.decode_present(p.decode_reply(send(servo, "FA AF 01 09 00 00 01 09", now_s)))


def mode(servo: SimServo) -> p.TorqueMode:
    return servo.torque_mode


def run(servo: SimServo, seconds: float, dt: float = 0.005) -> None:
    for _ in range(round(seconds / dt)):
        servo.step(dt)


def test_power_on_memory_map():
    servo = SimServo(1)
    rom = p.decode_reply(send(servo, p.read_block(1, p.ReplySelect.ROM))).fields()
    assert rom["model_number"] == MODEL_NUMBER
    assert rom["servo_id"] == 1
    assert rom["reverse"] == 0
    assert rom["baud_rate_code"] == 7
    assert rom["return_delay_code"] == 0
    assert rom["cw_angle_limit"] == pytest.approx(CW_ANGLE_LIMIT_DEG)
    assert rom["ccw_angle_limit"] == pytest.approx(CCW_ANGLE_LIMIT_DEG)
    assert rom["temperature_limit"] == TEMPERATURE_LIMIT_C
    ram = p.decode_reply(send(servo, p.read_block(1, p.ReplySelect.RAM))).fields()
    assert ram["max_torque"] == 100
    assert ram["torque_enable"] == p.TorqueMode.OFF
    assert mode(servo) is p.TorqueMode.OFF


def test_torque_on_brake_and_off_examples():
    servo = SimServo(1)
    assert send(servo, "FA AF 01 00 24 01 01 01 24") == b""
    assert mode(servo) is p.TorqueMode.ON
    assert servo.torque_cap_nm() == pytest.approx(servo.spec.max_torque_nm)
    assert send(servo, "FA AF 01 00 24 01 01 02 27") == b""
    assert mode(servo) is p.TorqueMode.BRAKE
    assert servo.torque_cap_nm() == pytest.approx(0.2 * servo.spec.max_torque_nm)
    send(servo, p.write_register(1, "torque_enable", 0))
    assert mode(servo) is p.TorqueMode.OFF
    assert servo.torque_cap_nm() == 0.0


def test_max_torque_example_lowers_the_cap():
    servo = SimServo(1)
    send(servo, "FA AF 01 00 24 01 01 01 24")
    send(servo, "FA AF 01 00 23 01 01 50 72")
    assert servo.register("max_torque") == 80
    assert servo.torque_cap_nm() == pytest.approx(0.8 * servo.spec.max_torque_nm)


def test_goal_position_examples_and_the_speed_limit():
    servo = SimServo(1)
    send(servo, "FA AF 01 00 24 01 01 01 24")
    send(servo, "FA AF 01 00 1E 02 01 84 03 9B")  # 90.0 deg
    assert servo.goal_deg == pytest.approx(90.0)
    run(servo, 0.1)
    # 60 deg per 0.17 s = 352.9 deg/s: 35.3 deg after 0.1 s, still moving.
    state = read_present(servo, 0.1)
    assert state.position_deg == pytest.approx(35.3, abs=0.1)
    assert state.speed_deg_per_s == pytest.approx(353, abs=1)
    assert state.current_ma == pytest.approx(servo.spec.moving_current_ma)
    assert state.time_s == pytest.approx(0.1)
    run(servo, 0.2)
    state = read_present(servo, 0.3)
    assert state.position_deg == pytest.approx(90.0)
    assert state.speed_deg_per_s == 0
    assert state.current_ma == pytest.approx(servo.spec.idle_current_ma)
    send(servo, "FA AF 01 00 1E 02 01 00 00 1C")  # back to 0.0 deg
    run(servo, 0.3)
    assert read_present(servo).position_deg == pytest.approx(0.0)


def test_goal_time_slows_the_move():
    servo = SimServo(1)
    send(servo, p.write_register(1, "torque_enable", 1))
    goal = p.REGISTER["goal_position"].encode(60.0) + p.REGISTER["goal_time"].encode(1.0)
    send(servo, p.write(1, p.REGISTER["goal_position"].address, goal))
    run(servo, 0.5)
    assert servo.position_deg == pytest.approx(30.0, abs=0.2)
    run(servo, 0.6)
    assert servo.position_deg == pytest.approx(60.0)


def test_torque_off_does_not_move_and_follows_the_shaft():
    servo = SimServo(1)
    send(servo, p.write_register(1, "goal_position", 45.0))
    run(servo, 0.3)
    assert servo.position_deg == 0.0
    servo.settle(12.0, 0.005, 9.6)  # pushed by hand
    assert servo.setpoint_deg == 12.0
    assert servo.torque_nm == 0.0
    send(servo, p.write_register(1, "torque_enable", 1))  # then it goes to its goal
    run(servo, 0.3)
    assert servo.position_deg == pytest.approx(45.0)


def test_present_block_gives_the_documented_reply_bytes():
    # PROTOCOL.md: position -120.2 deg, time 0, speed 0, current 6 mA, 45 C, 7.40 V.
    servo = SimServo(1)
    servo.position_deg = -120.2
    servo.current_ma = 6.0
    servo.temperature_c = 45.0
    servo.voltage_v = 7.40
    reply = send(servo, "FA AF 01 09 00 00 01 09")
    assert reply == hx(
        "FD DF 01 00 2A 12 01 4E FB 00 00 00 00 06 00 2D 00 E4 02 00 00 00 00 00 00 40"
    )


def test_address_specified_read_example():
    servo = SimServo(1)
    servo.position_deg = 12.5
    reply = send(servo, "FA AF 01 0F 2A 02 00 26")
    assert reply == p.reply(1, 0x2A, (125).to_bytes(2, "little"))
    assert len(reply) == p.expected_reply_bytes(p.decode_command(hx("FA AF 01 0F 2A 02 00 26")))  # type: ignore[arg-type]


def test_write_and_return_in_one_packet():
    servo = SimServo(1)
    reply = send(servo, "FA AF 01 09 24 01 01 01 2D")
    assert mode(servo) is p.TorqueMode.ON
    decoded = p.decode_reply(reply)
    assert (decoded.servo_id, decoded.address, len(decoded.data)) == (1, 0x2A, 18)
    assert p.decode_present(decoded).current_ma == 45


def test_every_fixed_block_and_ack():
    servo = SimServo(3)
    assert send(servo, p.CommandPacket(3, 0x01, 0, 0, 1).encode()) == bytes([p.ACK_BYTE])
    for select, (address, length) in p.REPLY_BLOCKS.items():
        decoded = p.decode_reply(send(servo, p.read_block(3, select)))
        assert (decoded.address, len(decoded.data)) == (address, length)
        assert decoded.data == bytes(servo.memory[address : address + length])
    assert send(servo, p.CommandPacket(3, 0x00, 0, 0, 1).encode()) == b""  # no reply asked
    assert send(servo, p.CommandPacket(3, 0x0E, 0, 0, 1).encode()) == b""  # reserved select


def test_flash_write_keeps_rom_across_reboot():
    servo = SimServo(1)
    send(servo, p.write_register(1, "cw_angle_limit", 100.0))
    send(servo, p.write_register(1, "torque_enable", 1))
    assert send(servo, "FA AF 01 40 FF 00 00 BE", now_s=0.0) == b""
    # About 1 s of flash writing: the servo ignores traffic meanwhile.
    assert send(servo, p.read_block(1, p.ReplySelect.PRESENT), now_s=0.5) == b""
    assert send(servo, p.read_block(1, p.ReplySelect.PRESENT), now_s=1.1) != b""
    send(servo, p.write_register(1, "ccw_angle_limit", -50.0), now_s=1.2)  # not flashed
    assert send(servo, "FA AF 01 20 FF 00 00 DE", now_s=1.3) == b""
    assert servo.register("cw_angle_limit") == pytest.approx(100.0)
    assert servo.register("ccw_angle_limit") == pytest.approx(CCW_ANGLE_LIMIT_DEG)
    assert mode(servo) is p.TorqueMode.OFF  # reboot: RAM at power-on values


def test_special_command_not_at_ff_is_a_bad_packet():
    servo = SimServo(1)
    assert send(servo, p.CommandPacket(1, 0x20, 0x00, 0, 0).encode()) == b""
    assert servo.status_flags() & p.ReplyFlag.BAD_PACKET


def test_broadcast_acts_but_never_replies():
    servo = SimServo(4)
    broadcast = p.CommandPacket(p.BROADCAST_ID, 0x09, 0x24, 1, 1, b"\x01").encode()
    assert send(servo, broadcast) == b""
    assert mode(servo) is p.TorqueMode.ON


def test_long_packet_record_sets_the_goal():
    servos = {sid: SimServo(sid) for sid in (1, 2, 3, 5)}
    packet = p.decode_command(hx("FA AF 00 00 1E 03 03 01 64 00 02 64 00 05 F4 01 ED"))
    assert isinstance(packet, p.LongPacket)
    for servo_id, payload in packet.records:
        servos[servo_id].handle_record(packet.address, payload)
    goals = {sid: s.register("goal_position") for sid, s in servos.items()}
    assert goals == pytest.approx({1: 10.0, 2: 10.0, 3: 0.0, 5: 50.0})


def test_read_only_registers_are_ignored():
    servo = SimServo(1)
    before = bytes(servo.memory)
    send(servo, p.write(1, 0x00, b"\x34\x12\x99"))  # model number and firmware
    send(servo, p.write(1, 0x0E, b"\x10\x00"))  # temperature limit
    send(servo, p.write(1, 0x2A, b"\x10\x27"))  # present position
    assert bytes(servo.memory) == before
    # A write spanning writable and read-only bytes changes only the writable ones.
    send(servo, p.write(1, 0x0C, b"\xaa\xbb\xcc\xdd"))
    assert servo.memory[0x0C:0x10] == b"\xaa\xbb" + before[0x0E:0x10]


def test_goal_is_clamped_to_the_angle_limits():
    servo = SimServo(1)
    send(servo, p.write_register(1, "goal_position", 150.0))
    assert servo.register("goal_position") == pytest.approx(CW_ANGLE_LIMIT_DEG)
    send(servo, p.write_register(1, "goal_position", -200.0))
    assert servo.register("goal_position") == pytest.approx(CCW_ANGLE_LIMIT_DEG)
    send(servo, p.write_register(1, "cw_angle_limit", 30.0))  # tighter limit: goal re-clamped
    send(servo, p.write_register(1, "goal_position", 45.0))
    assert servo.goal_deg == pytest.approx(30.0)


def test_rewriting_the_id_changes_who_answers():
    servo = SimServo(1)
    send(servo, p.write_register(1, "servo_id", 9))
    assert servo.servo_id == 9
    assert p.decode_reply(send(servo, p.read_block(9, p.ReplySelect.PRESENT))).servo_id == 9
    send(servo, p.write(9, 0x04, b"\x00"))  # 0 is not a servo ID: refused
    assert servo.servo_id == 9


def test_invalid_values_are_refused():
    servo = SimServo(1)
    send(servo, p.write(1, 0x24, b"\x07"))
    assert mode(servo) is p.TorqueMode.OFF
    assert servo.register("torque_enable") == 0
    send(servo, p.write(1, 0x23, b"\xc8"))  # 200 %
    assert servo.register("max_torque") == 100


def test_reverse_flips_the_direction():
    servo = SimServo(1)
    send(servo, p.write_register(1, "reverse", 1))
    send(servo, p.write_register(1, "torque_enable", 1))
    send(servo, p.write_register(1, "goal_position", 10.0))
    run(servo, 0.1)
    assert servo.position_deg == pytest.approx(-10.0)  # the mechanism turned the other way
    assert read_present(servo).position_deg == pytest.approx(10.0)  # reported in its own frame


def test_bad_packet_flag_is_reported_once():
    servo = SimServo(1)
    servo.note_bad_packet()
    first = p.decode_reply(send(servo, p.read_block(1, p.ReplySelect.PRESENT)))
    second = p.decode_reply(send(servo, p.read_block(1, p.ReplySelect.PRESENT)))
    assert first.status == p.ReplyFlag.BAD_PACKET
    assert second.status == p.ReplyFlag.NONE


def test_load_current_up_to_stall():
    servo = SimServo(1)
    send(servo, p.write_register(1, "torque_enable", 1))
    servo.setpoint_deg = 5.0
    servo.settle(0.0, 0.005, 9.6)  # held 5 deg short of the setpoint: 0.75 N m
    spec = servo.spec
    expected = spec.idle_current_ma + 0.75 / spec.max_torque_nm * (
        spec.stall_current_ma - spec.idle_current_ma
    )
    assert servo.current_ma == pytest.approx(expected)
    servo.setpoint_deg = 50.0
    servo.settle(0.0, 0.005, 9.6)  # far off: saturated at the cap, stall current
    assert servo.torque_nm == pytest.approx(spec.max_torque_nm)
    assert servo.current_ma == pytest.approx(spec.stall_current_ma)


def test_a_minute_at_stall_heats_visibly_but_safely():
    servo = SimServo(1)
    send(servo, p.write_register(1, "torque_enable", 1))
    servo.setpoint_deg = 50.0
    for _ in range(600):
        servo.settle(0.0, 0.1, 9.6)
    assert 40.0 < servo.temperature_c < TEMPERATURE_LIMIT_C - 5
    assert servo.status_flags() == 0


def test_thermal_alarm_cutout_and_release():
    servo = SimServo(1)
    send(servo, p.write_register(1, "torque_enable", 1))
    servo.extra_heat_w = 30.0
    flags_seen: list[int] = []
    for _ in range(2000):
        servo.step(0.1)
        flags = servo.status_flags()
        if not flags_seen or flags_seen[-1] != flags:
            flags_seen.append(flags)
        if flags & p.ReplyFlag.TEMPERATURE_ERROR:
            break
    assert flags_seen == [0, 0x20, 0xA0]
    assert mode(servo) is p.TorqueMode.OFF
    assert servo.register("torque_enable") == 0
    servo.extra_heat_w = 0.0
    send(servo, p.write_register(1, "torque_enable", 1))  # still hot: refused
    assert mode(servo) is p.TorqueMode.OFF
    while servo.temperature_c >= TEMPERATURE_LIMIT_C - 10:
        servo.step(1.0)
    assert servo.status_flags() == p.ReplyFlag.TEMPERATURE_ERROR  # latched
    send(servo, p.write_register(1, "torque_enable", 1))
    assert mode(servo) is p.TorqueMode.ON
    assert servo.status_flags() == 0


@given(
    servo_id=st.integers(1, 127),
    flags=st.integers(0, 255),
    address=st.integers(0, 127),
    data=st.binary(min_size=1, max_size=40),
)
def test_encode_reply_is_the_codec(servo_id, flags, address, data):
    data = data[: 128 - address]
    assert encode_reply(servo_id, flags, address, data) == p.reply(servo_id, address, data, flags)
