"""The bus's own logic on a scripted line: timeouts, retries, resync, echo, ACK and counters.

The line here is a script (each request gets the bytes a test says), so every failure mode can be
produced exactly. The bus against the real simulator is tested in test_bus_sim.py.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import pytest
import structlog

from controller.bus import requests
from controller.bus.bus import Bus, BusConfig, ReadOutcome, ReadPlan
from wormcore import protocol as p
from wormcore.errors import ProtocolError, TransportError

PRESENT = p.REPLY_BLOCKS[p.ReplySelect.PRESENT]


def present_reply(
    servo_id: int, position_deg: float = 12.5, current_ma: int = 45, flags: int = 0
) -> bytes:
    data = bytearray(PRESENT[1])
    data[0:2] = p.REGISTER["present_position"].encode(position_deg)
    data[6:8] = p.REGISTER["present_current"].encode(current_ma)
    data[8:10] = p.REGISTER["present_temperature"].encode(30)
    data[10:12] = p.REGISTER["present_voltage"].encode(9.6)
    return p.reply(servo_id, PRESENT[0], bytes(data), flags)


class ScriptedLine:
    """A Transport whose answers come from ``respond(request) -> bytes`` (may be b"")."""

    def __init__(self, respond: Callable[[bytes], bytes], baud: int = 115200) -> None:
        self.name = "scripted"
        self.baud = baud
        self.respond = respond
        self.written: list[bytes] = []
        self.deadlines: list[float] = []
        self.write_times: list[float] = []
        self._rx = bytearray()

    async def write(self, data: bytes) -> None:
        self.written.append(bytes(data))
        self.write_times.append(asyncio.get_running_loop().time())
        self._rx += self.respond(bytes(data))

    async def read(self, max_bytes: int, deadline: float) -> bytes:
        self.deadlines.append(deadline)
        if self._rx:
            chunk = bytes(self._rx[:max_bytes])
            del self._rx[:max_bytes]
            return chunk
        delay = deadline - asyncio.get_running_loop().time()
        if delay > 0:
            await asyncio.sleep(delay)
        return b""

    def discard_input(self) -> int:
        n = len(self._rx)
        self._rx.clear()
        return n

    def close(self) -> None:
        pass


def run(coro):
    return asyncio.run(coro)


def test_good_reply_is_returned_and_counted():
    line = ScriptedLine(lambda req: present_reply(req[2]))
    bus = Bus(line)
    result = run(bus.transact(p.read_block(3, p.ReplySelect.PRESENT)))
    assert result.ok and result.reply is not None
    assert p.decode_present(result.reply).position_deg == pytest.approx(12.5)
    c = bus.servo_counters(3)
    assert (c.requests, c.replies, c.tx_bytes, c.rx_bytes) == (1, 1, 8, 26)
    assert bus.counters.timeouts == 0


def test_read_timeout_follows_bytes_baud_and_return_delay():
    line = ScriptedLine(lambda req: b"")
    config = BusConfig(baud=115200, return_delay_s=300e-6, timeout_margin_s=0.001, retries=0)
    bus = Bus(line, config)

    async def go():
        return await bus.transact(p.read_block(1, p.ReplySelect.PRESENT))

    result = run(go())
    assert not result.ok and result.error == "timeout"
    waited = line.deadlines[0] - line.write_times[0]
    expected = (8 + 26) * 10 / 115200 + 300e-6 + 0.001
    # The bus takes its start time just before the write is recorded: the gap between the two
    # can only make the measured wait shorter (by a scheduling delay), never longer.
    assert expected - 1e-3 < waited <= expected + 1e-6


def test_timeout_scales_with_baud_rate():
    waits = []
    for baud in (9600, 19200, 38400):  # slow lines: waits of 9-35 ms dwarf scheduling jitter
        line = ScriptedLine(lambda req: b"", baud=baud)
        bus = Bus(line, BusConfig(baud=baud, timeout_margin_s=0.0, retries=0))
        run(bus.transact(p.read_block(1, p.ReplySelect.PRESENT)))
        waits.append(line.deadlines[0] - line.write_times[0])
    assert waits[0] > waits[1] > waits[2]
    assert waits[0] / waits[2] == pytest.approx(4.0, rel=0.05)


def test_dead_servo_retries_a_bounded_number_of_times():
    line = ScriptedLine(lambda req: b"" if req[2] == 2 else present_reply(req[2]))
    bus = Bus(line, BusConfig(retries=2, timeout_margin_s=0.0005))
    result = run(bus.transact(p.read_block(2, p.ReplySelect.PRESENT)))
    assert not result.ok and result.attempts == 3
    assert len(line.written) == 3
    c = bus.servo_counters(2)
    assert (c.timeouts, c.retries, c.failures, c.replies) == (3, 2, 1, 0)


def test_junk_before_reply_is_skipped_and_counted():
    line = ScriptedLine(lambda req: b"\x00\xfd\x13\x37" + present_reply(req[2]))
    bus = Bus(line)
    result = run(bus.transact(p.read_block(4, p.ReplySelect.PRESENT)))
    assert result.ok
    assert bus.servo_counters(4).junk_bytes == 4


def test_checksum_error_is_retried_and_never_accepted():
    state = {"n": 0}

    def respond_once_bad(req: bytes) -> bytes:
        state["n"] += 1
        reply = bytearray(present_reply(req[2], position_deg=-33.3))
        if state["n"] == 1:
            reply[8] ^= 0x10  # a data byte: the position changes, so the checksum fails
        return bytes(reply)

    line = ScriptedLine(respond_once_bad)
    bus = Bus(line, BusConfig(timeout_margin_s=0.0005))
    result = run(bus.transact(p.read_block(5, p.ReplySelect.PRESENT)))
    assert result.ok and result.attempts == 2
    assert p.decode_present(result.reply).position_deg == pytest.approx(-33.3)
    c = bus.servo_counters(5)
    assert (c.checksum_errors, c.retries) == (1, 1)


def test_reply_from_another_servo_is_rejected():
    line = ScriptedLine(lambda req: present_reply(9))
    bus = Bus(line, BusConfig(retries=1, timeout_margin_s=0.0005))
    result = run(bus.transact(p.read_block(8, p.ReplySelect.PRESENT)))
    assert not result.ok and result.error == "packet"
    assert "servo 9" in (result.message or "")
    assert bus.servo_counters(8).packet_errors == 2


def test_reply_for_another_range_is_rejected():
    line = ScriptedLine(lambda req: p.reply(req[2], 0x2A, b"\x00\x00"))
    bus = Bus(line, BusConfig(retries=0, timeout_margin_s=0.0005))
    result = run(bus.transact(p.read_block(1, p.ReplySelect.PRESENT)))
    assert not result.ok and result.error == "packet"


def test_implausible_values_are_rejected():
    bad = bytearray(PRESENT[1])
    bad[10:12] = (5000).to_bytes(2, "little")  # 50.00 V
    line = ScriptedLine(lambda req: p.reply(req[2], PRESENT[0], bytes(bad)))
    bus = Bus(line, BusConfig(retries=0, timeout_margin_s=0.0005))
    result = run(bus.transact(p.read_block(1, p.ReplySelect.PRESENT)))
    assert not result.ok and "implausible present_voltage" in (result.message or "")


def test_short_read_is_counted_as_such():
    line = ScriptedLine(lambda req: present_reply(req[2])[:-3])
    bus = Bus(line, BusConfig(retries=0, timeout_margin_s=0.0005))
    result = run(bus.transact(p.read_block(1, p.ReplySelect.PRESENT)))
    assert not result.ok and result.error == "short_read"
    assert bus.servo_counters(1).short_reads == 1


def test_echo_is_discarded():
    line = ScriptedLine(lambda req: req + present_reply(req[2]))
    bus = Bus(line, BusConfig(echo=True))
    result = run(bus.transact(p.read_block(6, p.ReplySelect.PRESENT)))
    assert result.ok
    assert bus.servo_counters(6).echo_errors == 0
    assert bus.servo_counters(6).rx_bytes == 8 + 26


def test_echo_timeout_accounts_for_echo_bytes():
    line = ScriptedLine(lambda req: req)  # echo only, servo silent
    bus = Bus(line, BusConfig(echo=True, retries=0, timeout_margin_s=0.0005))
    result = run(bus.transact(p.read_block(6, p.ReplySelect.PRESENT)))
    assert not result.ok and result.error == "timeout"
    # the message names the window the reply had (it once named the time left: "-0.9 ms")
    cfg = bus.config
    window_ms = 1000 * (cfg.return_delay_s + 26 * cfg.byte_time_s + cfg.timeout_margin_s)
    assert result.message == f"no reply within {window_ms:.1f} ms"


def test_ack_and_nack():
    line = ScriptedLine(lambda req: bytes([p.ACK_BYTE]) if req[2] == 1 else bytes([p.NACK_BYTE]))
    bus = Bus(line, BusConfig(retries=0, timeout_margin_s=0.0005))
    ok = run(bus.transact(p.write_register(1, "torque_enable", 1, reply=p.ReplySelect.ACK)))
    nack = run(bus.transact(p.write_register(2, "torque_enable", 1, reply=p.ReplySelect.ACK)))
    assert ok.ok
    assert not nack.ok and nack.error == "nack"


def test_long_packets_do_not_wait_for_replies_but_occupy_the_line():
    line = ScriptedLine(lambda req: b"" if req[2] == 0 else present_reply(req[2]))
    bus = Bus(line, BusConfig(retries=0, timeout_margin_s=0.0))

    async def go():
        await bus.write_goals(dict.fromkeys(range(1, 25), 10.0))
        await bus.transact(p.read_block(1, p.ReplySelect.PRESENT))

    run(go())
    goal_bytes = 7 + 24 * 3 + 1
    assert len(line.written[0]) == goal_bytes
    # The read's deadline counts the goal packet still leaving the UART ahead of it.
    waited = line.deadlines[0] - line.write_times[0]
    assert waited >= (goal_bytes + 8 + 26) * 10 / 115200


def test_read_plan_block_and_fields():
    block = ReadPlan(tuple(range(1, 25)))
    assert block.request(1).packet == bytes.fromhex("FA AF 01 09 00 00 01 09")
    assert block.reply_bytes == 26
    assert block.goal_packet_bytes() == 80
    fields = ReadPlan((1, 2), fields=("present_position", "present_current"))
    assert fields.request(1).packet == p.read_memory(1, 0x2A, 8)
    assert fields.reply_bytes == 16
    config = BusConfig()
    # PROTOCOL.md: a status read is about 3.1 ms, a 24-servo goal packet about 6.9 ms.
    assert config.wire_time_s(8, 26) == pytest.approx(3.05e-3, abs=0.1e-3)
    assert block.wire_time_s(config) == pytest.approx(24 * 3.05e-3 + 6.94e-3, rel=0.02)
    with pytest.raises(ValueError, match="unknown register"):
        ReadPlan((1,), fields=("nope",))
    with pytest.raises(ValueError, match="repeat"):
        ReadPlan((1, 1))


def test_cycle_reports_failed_servos_and_reads_the_rest():
    line = ScriptedLine(lambda req: b"" if req[2] in (0, 7) else present_reply(req[2]))
    bus = Bus(line, BusConfig(retries=1, timeout_margin_s=0.0005))
    plan = ReadPlan(tuple(range(1, 9)))
    result = run(bus.cycle(plan, goals_deg=dict.fromkeys(range(1, 9), 0.0)))
    assert result.failed == (7,)
    assert result.readings[7] is None
    assert all(result.readings[i] is not None for i in range(1, 9) if i != 7)
    assert bus.servo_counters(7).timeouts == 2
    assert bus.servo_counters(3).timeouts == 0


def test_outcome_values_and_status_come_with_the_transaction():
    line = ScriptedLine(lambda req: present_reply(req[2], flags=0x20) if req[2] != 9 else b"")
    bus = Bus(line, BusConfig(retries=0, timeout_margin_s=0.0005))
    plan = ReadPlan((3, 9))
    good = run(bus.transact(plan.request(3)))
    assert good.outcome is ReadOutcome.OK and good.ok and good.error is None
    assert good.values == good.reply.fields()
    assert good.status == p.ReplyFlag.TEMPERATURE_ALARM
    silent = run(bus.transact(plan.request(9)))
    assert silent.outcome is ReadOutcome.TIMEOUT and silent.outcome.silent
    assert silent.values is None and silent.status == p.ReplyFlag.NONE


def test_kinds_of_packet_error_are_told_apart():
    bad = bytearray(PRESENT[1])
    bad[10:12] = (5000).to_bytes(2, "little")
    answers = {
        1: present_reply(9),  # another servo
        2: p.reply(2, PRESENT[0], bytes(bad)),  # implausible
        3: p.reply(3, 0x2A, b"\x00\x00") + bytes(24),  # other memory, then the line is done
    }
    line = ScriptedLine(lambda req: answers[req[2]])
    bus = Bus(line, BusConfig(retries=0, timeout_margin_s=0.0005))
    outcomes = [run(bus.transact(requests.read_block(i, p.ReplySelect.PRESENT))) for i in answers]
    assert [r.outcome for r in outcomes] == [
        ReadOutcome.MISMATCH,
        ReadOutcome.IMPLAUSIBLE,
        ReadOutcome.MISMATCH,
    ]
    assert [r.error for r in outcomes] == ["packet"] * 3


def test_bytes_and_typed_requests_go_the_same_way():
    line = ScriptedLine(lambda req: b"" if req[2] == 0 else present_reply(req[2]))
    bus = Bus(line)
    typed = run(bus.transact(requests.read_block(2, p.ReplySelect.PRESENT)))
    raw = run(bus.transact(p.read_block(2, p.ReplySelect.PRESENT)))
    assert typed == raw
    assert line.written == [p.read_block(2, p.ReplySelect.PRESENT)] * 2
    goals = run(bus.transact(requests.goal_positions({1: 10.0})))
    assert goals.ok and goals.servo_id == 0
    with pytest.raises(ProtocolError, match="use transact"):
        run(bus.send(requests.read_block(2, p.ReplySelect.PRESENT)))
    assert bus.servo_counters(2).requests == 2


# ----------------------------------------------------------------------------- ping, ROM, baud

# Servo 3's ACK request, summed by hand: 03^01^FF^00^00 = FD.
PING_3 = bytes.fromhex("FA AF 03 01 FF 00 00 FD")
# A ROM area (0..29) written out by hand: model 0x3010, firmware 0x12, ID 5, reverse 0, baud code
# 07 (115200), return delay 00, CW limit +120.0 deg (1200 = 04B0), CCW -120.0 (FB50), temperature
# limit 80 C (0x0E), compliance margins 02 02, slopes 08 08, punch 0008.
ROM_5 = bytes.fromhex(
    "10 30 12 00 05 00 07 00 B0 04 50 FB 00 00 50 00 00 00 00 00 00 00 00 00 02 02 08 08 08 00"
)


class BaudLine(ScriptedLine):
    """A scripted line whose rate can be changed while open (as a tty's)."""

    def __init__(self, respond: Callable[[bytes], bytes], baud: int = 115200) -> None:
        super().__init__(respond, baud)
        self.baud_changes: list[tuple[float, int]] = []

    def set_baud(self, baud: int) -> None:
        self.baud_changes.append((asyncio.get_running_loop().time(), baud))
        self.baud = baud


def test_ping_is_the_ack_request_and_only_a_07_is_an_answer():
    answers = {1: bytes([p.ACK_BYTE]), 2: bytes([p.NACK_BYTE]), 3: b"", 4: b"\x47"}
    line = ScriptedLine(lambda req: answers[req[2]])
    config = BusConfig(return_delay_s=100e-6, timeout_margin_s=0.002, retries=2)
    bus = Bus(line, config)

    async def go():
        return [await bus.ping(i) for i in (3, 1, 2, 4)]

    assert run(go()) == [False, True, False, False]
    assert line.written[0] == PING_3
    assert line.written[1] == bytes.fromhex("FA AF 01 01 FF 00 00 FF")
    assert len(line.written) == 4  # no retry by default: a missing ID costs one timeout
    # The silent ID waited the computed window: request and one ACK byte, return delay, margin.
    waited = line.deadlines[0] - line.write_times[0]
    expected = (8 + 1) * 10 / 115200 + 100e-6 + 0.002
    assert expected - 1e-3 < waited <= expected + 1e-6
    assert bus.servo_counters(2).packet_errors == 1  # the NACK: a refusal
    assert bus.servo_counters(3).timeouts == 1


def test_ping_retries_only_when_asked_and_never_logs_a_silence():
    line = ScriptedLine(lambda req: b"")
    bus = Bus(line, BusConfig(timeout_margin_s=0.0005))
    with structlog.testing.capture_logs() as logs:
        assert run(bus.ping(3, retries=2)) is False
        run(bus.transact(p.read_block(4, p.ReplySelect.PRESENT), retries=0))
    assert line.written[:3] == [PING_3] * 3
    assert bus.servo_counters(3).timeouts == 3  # counted all the same
    assert [(entry["event"], entry["servo"]) for entry in logs] == [
        ("servo_transaction_failed", 4)  # the read's, not the ping's
    ]


def test_read_rom_decodes_the_block_by_register_name():
    line = ScriptedLine(lambda req: p.reply(req[2], 0x00, ROM_5) if req[2] == 5 else b"")
    bus = Bus(line, BusConfig(retries=0, timeout_margin_s=0.0005))
    rom = run(bus.read_rom(5))
    assert line.written[0] == bytes.fromhex("FA AF 05 03 00 00 01 07")  # 05^03^00^00^01 = 07
    assert rom is not None
    assert rom["model_number"] == 0x3010
    assert rom["firmware_version"] == 0x12
    assert (rom["servo_id"], rom["reverse"], rom["baud_rate_code"]) == (5, 0, 7)
    assert rom["return_delay_code"] == 0
    assert rom["cw_angle_limit"] == pytest.approx(120.0)
    assert rom["ccw_angle_limit"] == pytest.approx(-120.0)
    assert rom["temperature_limit"] == 80
    assert rom["punch"] == 8
    assert run(bus.read_rom(6)) is None


def test_read_registers_reads_one_span_by_name():
    line = ScriptedLine(lambda req: p.reply(req[2], 0x23, b"\x50\x01"))
    bus = Bus(line, BusConfig(retries=0, timeout_margin_s=0.0005))
    values = run(bus.read_registers(2, "max_torque", "torque_enable"))
    assert line.written[0] == bytes.fromhex("FA AF 02 0F 23 02 00 2C")  # 02^0F^23^02^00 = 2C
    assert values == {"max_torque": 80, "torque_enable": 1}
    with pytest.raises(ProtocolError, match="unknown register 'nope'"):
        run(bus.read_registers(2, "nope"))


def test_set_baud_moves_the_port_and_every_computed_timeout():
    line = BaudLine(lambda req: b"")
    bus = Bus(line, BusConfig(baud=115200, timeout_margin_s=0.0, retries=0))

    async def go():
        await bus.ping(1)
        await bus.set_baud(9600)
        await bus.ping(1)

    run(go())
    assert [baud for _, baud in line.baud_changes] == [9600]
    assert line.baud == 9600 and bus.config.baud == 9600
    fast, slow = (d - t for d, t in zip(line.deadlines, line.write_times, strict=True))
    assert slow == pytest.approx((8 + 1) * 10 / 9600 + 100e-6, abs=0.5e-3)
    assert fast == pytest.approx((8 + 1) * 10 / 115200 + 100e-6, abs=0.5e-3)
    with pytest.raises(ValueError, match="baud must be positive"):
        run(bus.set_baud(0))
    assert bus.config.baud == 9600


def test_set_baud_waits_until_the_bytes_at_the_old_rate_are_out():
    line = BaudLine(lambda req: b"", baud=9600)
    bus = Bus(line, BusConfig(baud=9600, retries=0))

    async def go():
        await bus.write_goals(dict.fromkeys(range(1, 25), 0.0))  # 80 bytes: 83 ms at 9600
        await bus.set_baud(460800)

    run(go())
    ((changed_at, baud),) = line.baud_changes
    assert baud == 460800
    assert changed_at - line.write_times[0] >= 80 * 10 / 9600 - 1e-3


def test_set_baud_refused_by_a_transport_that_cannot_and_the_bus_stays_up():
    bus = Bus(ScriptedLine(lambda req: b""))
    assert not bus.baud_settable
    with pytest.raises(TransportError, match="cannot change its baud rate"):
        run(bus.set_baud(460800))
    assert not bus.lost and bus.config.baud == 115200


def test_a_reopened_port_follows_the_moved_baud():
    first = BaudLine(lambda req: b"")
    second = BaudLine(lambda req: b"")  # the opener knows only the configured 115200
    bus = Bus(first, BusConfig(), reopen=lambda: second)

    async def go():
        await bus.set_baud(460800)
        await bus.reopen()

    run(go())
    assert bus.transport is second
    assert second.baud == 460800 and [b for _, b in second.baud_changes] == [460800]
