"""The bus's own logic on a scripted line: timeouts, retries, resync, echo, ACK and counters.

The line here is a script (each request gets the bytes a test says), so every failure mode can be
produced exactly. The bus against the real simulator is tested in test_bus_sim.py.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import pytest

from controller.bus import requests
from controller.bus.bus import Bus, BusConfig, ReadOutcome, ReadPlan
from wormcore import protocol as p
from wormcore.errors import ProtocolError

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
