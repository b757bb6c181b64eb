"""The sans-IO exchange and the typed requests, against the byte vectors of PROTOCOL.md.

Every packet below is written out by hand (the vectors of PROTOCOL.md, or derived from them with
the XOR checksum worked out in the comment), never produced by the code under test.
"""

from __future__ import annotations

import random

import pytest

from controller.bus import requests
from controller.bus.exchange import (
    NEED_MORE,
    Exchange,
    Failure,
    Limits,
    NeedMore,
    ReadOutcome,
    Reply,
)
from controller.bus.requests import Expect
from wormcore import protocol as p
from wormcore.errors import ProtocolError

# PROTOCOL.md: "servo 1: return the 42..59 block" and its example reply.
READ_PRESENT = bytes.fromhex("FA AF 01 09 00 00 01 09")
PRESENT_REPLY = bytes.fromhex(
    "FD DF 01 00 2A 12 01 4E FB 00 00 00 00 06 00 2D 00 E4 02 00 00 00 00 00 00 40"
)
# PROTOCOL.md: "servo 1: return 2 bytes from address 0x2A"; its reply carries the position of
# the example above: sum 01^00^2A^02^01^4E^FB = 9D.
READ_POSITION = bytes.fromhex("FA AF 01 0F 2A 02 00 26")
POSITION_REPLY = bytes.fromhex("FD DF 01 00 2A 02 01 4E FB 9D")
# The example reply as if from servo 2: the ID byte 01 -> 02 flips the sum 40 -> 43.
PRESENT_REPLY_FROM_2 = bytes.fromhex(
    "FD DF 02 00 2A 12 01 4E FB 00 00 00 00 06 00 2D 00 E4 02 00 00 00 00 00 00 43"
)
# "servo 1 torque on", asking for an ACK (Flags 01): sum 01^01^24^01^01^01 = 25.
TORQUE_ON_ACK = bytes.fromhex("FA AF 01 01 24 01 01 01 25")


def present_request() -> requests.Request:
    return requests.read_block(1, p.ReplySelect.PRESENT)


def feed_all(exchange: Exchange, chunks: list[bytes]) -> list[Reply | Failure | NeedMore]:
    return [exchange.feed(chunk) for chunk in chunks]


def bytewise(data: bytes) -> list[bytes]:
    return [data[i : i + 1] for i in range(len(data))]


# ----------------------------------------------------------------------------- requests


def test_requests_carry_their_packet_and_their_answer():
    read = present_request()
    assert read.packet == READ_PRESENT
    assert (read.servo_id, read.expect, read.reply_bytes, read.reply_range) == (
        1,
        Expect.REPLY,
        26,
        (42, 18),
    )
    position = requests.read_memory(1, 0x2A, 2)
    assert position.packet == READ_POSITION
    assert (position.reply_bytes, position.reply_range) == (10, (0x2A, 2))
    both = requests.write(1, 0x24, b"\x01", p.ReplySelect.PRESENT)
    assert both.packet == bytes.fromhex("FA AF 01 09 24 01 01 01 2D")
    assert (both.expect, both.reply_bytes, both.reply_range) == (Expect.REPLY, 26, (42, 18))
    torque = requests.write_register(1, "torque_enable", 1)
    assert torque.packet == bytes.fromhex("FA AF 01 00 24 01 01 01 24")
    assert torque.expect is Expect.NOTHING and torque.single
    acked = requests.write_register(1, "torque_enable", 1, reply=p.ReplySelect.ACK)
    assert acked.packet == TORQUE_ON_ACK
    assert (acked.expect, acked.reply_bytes, acked.reply_range) == (Expect.ACK, 1, None)
    flash = requests.special(1, p.CommandFlag.WRITE_FLASH)
    assert flash.packet == bytes.fromhex("FA AF 01 40 FF 00 00 BE")
    assert flash.expect is Expect.NOTHING
    reboot = requests.special(1, p.CommandFlag.REBOOT)
    assert reboot.packet == bytes.fromhex("FA AF 01 20 FF 00 00 DE")
    assert len(read) == 8


def test_the_ack_request_expects_one_byte_and_a_nack_is_a_refusal():
    # Futaba's ACK request for servo 1, summed by hand: 01^01^FF^00^00 = FF.
    ping = requests.ack_request(1)
    assert ping.packet == bytes.fromhex("FA AF 01 01 FF 00 00 FF")
    assert (ping.servo_id, ping.expect, ping.reply_bytes, ping.reply_range) == (
        1,
        Expect.ACK,
        1,
        None,
    )
    assert requests.from_packet(ping.packet) == ping
    assert Exchange(ping).feed(b"\x07") == Reply(None, None)
    nack = Exchange(ping).feed(b"\x08")
    assert isinstance(nack, Failure) and nack.outcome is ReadOutcome.NACK
    garbled = Exchange(ping).feed(b"\x47")
    assert isinstance(garbled, Failure) and garbled.outcome is ReadOutcome.MALFORMED
    with pytest.raises(ProtocolError, match="servo ID 255"):
        requests.ack_request(p.BROADCAST_ID)


def test_goal_packet_is_the_protocol_vector():
    goals = requests.goal_positions({1: 10.0, 2: 10.0, 5: 50.0})
    assert goals.packet == bytes.fromhex("FA AF 00 00 1E 03 03 01 64 00 02 64 00 05 F4 01 ED")
    assert (goals.servo_id, goals.expect, goals.single) == (0, Expect.NOTHING, False)


def test_goal_packet_matches_the_codec_for_any_angles():
    rng = random.Random(12)
    for _ in range(200):
        ids = rng.sample(range(1, 128), rng.randint(1, 30))
        angles = {i: rng.uniform(-3276.8, 3276.7) for i in ids}
        assert requests.goal_positions(angles).packet == p.goal_positions(angles)
        t = rng.uniform(0.0, 655.35)
        assert requests.goal_positions(angles, t).packet == p.goal_positions(angles, t)


@pytest.mark.parametrize(
    ("angles", "goal_time_s"),
    [
        ({}, None),
        ({1: 4000.0}, None),  # beyond the register
        ({0: 1.0}, None),  # not a servo ID
        ({128: 1.0}, None),
        ({1: 1.0}, -1.0),  # a negative goal time
        ({0: 4000.0}, -1.0),  # several faults: the codec's first complaint
    ],
)
def test_goal_packet_refuses_what_the_codec_refuses(angles, goal_time_s):
    with pytest.raises(ProtocolError) as codec:
        p.goal_positions(angles, goal_time_s)
    with pytest.raises(ProtocolError) as typed:
        requests.goal_positions(angles, goal_time_s)
    assert str(typed.value) == str(codec.value)


def test_from_packet_decodes_once_to_the_same_request():
    for built in (
        present_request(),
        requests.read_memory(1, 0x2A, 2),
        requests.write(1, 0x24, b"\x01", p.ReplySelect.PRESENT),
        requests.write_register(1, "torque_enable", 1, reply=p.ReplySelect.ACK),
        requests.special(1, p.CommandFlag.REBOOT),
        requests.goal_positions({1: 10.0, 2: 10.0, 5: 50.0}),
        requests.write(p.BROADCAST_ID, 0x24, b"\x00"),
    ):
        assert requests.from_packet(built.packet) == built
    with pytest.raises(ProtocolError):
        requests.from_packet(READ_PRESENT[:-1] + b"\x00")


# ----------------------------------------------------------------------------- outcomes


def test_outcomes_keep_the_error_names_the_bus_always_reported():
    assert ReadOutcome.OK.error is None and ReadOutcome.OK.ok
    assert ReadOutcome.TIMEOUT.error == "timeout" and ReadOutcome.TIMEOUT.silent
    assert ReadOutcome.SHORT_READ.error == "short_read"
    assert ReadOutcome.CHECKSUM.error == "checksum"
    assert ReadOutcome.NACK.error == "nack"
    for kind in (ReadOutcome.MALFORMED, ReadOutcome.MISMATCH, ReadOutcome.IMPLAUSIBLE):
        assert kind.error == "packet" and not kind.ok and not kind.silent


# ----------------------------------------------------------------------------- the exchange


def test_the_protocol_example_reply_in_one_piece():
    exchange = Exchange(present_request())
    event = exchange.feed(PRESENT_REPLY)
    assert isinstance(event, Reply) and event.packet is not None and event.values is not None
    assert event.packet.servo_id == 1 and event.packet.address == 0x2A
    assert event.values["present_position"] == pytest.approx(-120.2)
    assert event.values["present_time"] == 0.0
    assert event.values["present_speed"] == 0.0
    assert event.values["present_current"] == 6.0
    assert event.values["present_temperature"] == 45.0
    assert event.values["present_voltage"] == pytest.approx(7.40)
    assert event.values == event.packet.fields()
    assert exchange.verdict is event
    assert (exchange.rx_bytes, exchange.received, exchange.troubled) == (26, 26, False)


def test_a_reply_fed_one_byte_at_a_time():
    exchange = Exchange(present_request())
    events = feed_all(exchange, bytewise(PRESENT_REPLY))
    assert events[:-1] == [NEED_MORE] * 25
    last, whole = events[-1], Exchange(present_request()).feed(PRESENT_REPLY)
    assert isinstance(last, Reply) and isinstance(whole, Reply)
    assert last.values == whole.values


def test_an_address_read():
    event = Exchange(requests.read_memory(1, 0x2A, 2)).feed(POSITION_REPLY)
    assert isinstance(event, Reply) and event.values is not None
    assert list(event.values) == ["present_position"]
    assert event.values["present_position"] == pytest.approx(-120.2)


@pytest.mark.parametrize("split", [False, True])
def test_the_echo_is_dropped(split):
    exchange = Exchange(present_request(), echo=True)
    stream = READ_PRESENT + PRESENT_REPLY
    events = feed_all(exchange, bytewise(stream) if split else [stream])
    assert isinstance(events[-1], Reply)
    assert set(events[:-1]) <= {NEED_MORE}
    assert (exchange.echo_errors, exchange.rx_bytes, exchange.received) == (0, 34, 26)


def test_a_garbled_echo_is_counted_and_the_reply_still_taken():
    exchange = Exchange(present_request(), echo=True)
    garbled = READ_PRESENT[:3] + b"\x55" + READ_PRESENT[4:]
    assert exchange.feed(garbled) is NEED_MORE
    assert isinstance(exchange.feed(PRESENT_REPLY), Reply)
    assert exchange.echo_errors == 1


def test_an_echo_alone_is_a_timeout():
    exchange = Exchange(present_request(), echo=True, window_s=0.0032)
    assert exchange.feed(READ_PRESENT) is NEED_MORE
    failure = exchange.end()
    assert failure == Failure(ReadOutcome.TIMEOUT, "no reply within 3.2 ms")
    assert (exchange.timeouts, exchange.received) == (1, 0)


@pytest.mark.parametrize("split", [False, True])
def test_garbage_before_the_header_is_skipped(split):
    exchange = Exchange(present_request())
    stream = b"\x00\xfd\x13\x37" + PRESENT_REPLY
    events = feed_all(exchange, bytewise(stream) if split else [stream])
    assert isinstance(events[-1], Reply)
    assert exchange.junk_bytes == 4 and exchange.packet_errors == 0


def test_a_bad_checksum_fails_once_the_servo_has_finished():
    corrupt = PRESENT_REPLY[:-1] + b"\x41"
    exchange = Exchange(present_request())
    events = feed_all(exchange, bytewise(corrupt))
    assert events[:-1] == [NEED_MORE] * 25
    failure = events[-1]
    assert isinstance(failure, Failure) and failure.outcome is ReadOutcome.CHECKSUM
    assert failure.outcome.error == "checksum"
    assert exchange.checksum_errors == 1
    whole = Exchange(present_request())
    assert whole.feed(corrupt) == failure  # in one piece: the same verdict


def test_a_good_reply_after_a_corrupt_one_is_taken():
    corrupt = bytearray(PRESENT_REPLY)
    corrupt[7] ^= 0x10  # a data byte: the checksum fails
    exchange = Exchange(present_request())
    event = exchange.feed(bytes(corrupt) + PRESENT_REPLY)
    assert isinstance(event, Reply)
    assert exchange.checksum_errors == 1


def test_a_reply_from_the_wrong_servo():
    exchange = Exchange(present_request())
    failure = exchange.feed(PRESENT_REPLY_FROM_2)
    assert failure == Failure(ReadOutcome.MISMATCH, "reply from servo 2, expected 1")
    assert failure.outcome.error == "packet"
    assert exchange.packet_errors == 1
    with pytest.raises(RuntimeError):
        exchange.feed(PRESENT_REPLY)  # the exchange is over: a retry is a new one


def test_a_reply_for_other_memory():
    exchange = Exchange(present_request())
    assert exchange.feed(POSITION_REPLY) is NEED_MORE  # 10 of the 26 bytes: more may come
    failure = exchange.end()
    assert failure == Failure(ReadOutcome.MISMATCH, "reply covers 42+2, expected 42+18")


def test_implausible_values():
    data = bytearray(PRESENT_REPLY)
    data[17:19] = (5000).to_bytes(2, "little")  # present voltage 50.00 V
    data[-1] = p.checksum(data[2:-1])
    failure = Exchange(present_request()).feed(bytes(data))
    assert failure == Failure(ReadOutcome.IMPLAUSIBLE, "implausible present_voltage 50.0")
    assert isinstance(Exchange(present_request(), limits=None).feed(bytes(data)), Reply)
    lenient = Limits({"present_voltage": (0.0, 60.0)})
    assert isinstance(Exchange(present_request(), limits=lenient).feed(bytes(data)), Reply)


def test_a_reply_that_stops_part_way():
    exchange = Exchange(present_request())
    assert exchange.feed(PRESENT_REPLY[:23]) is NEED_MORE
    failure = exchange.end()
    assert failure == Failure(ReadOutcome.SHORT_READ, "reply stopped after 23 of 26 bytes")
    assert exchange.short_reads == 1 and exchange.timeouts == 0
    with pytest.raises(RuntimeError):
        exchange.end()


def test_silence():
    exchange = Exchange(present_request(), window_s=0.00816)
    assert exchange.end() == Failure(ReadOutcome.TIMEOUT, "no reply within 8.2 ms")
    assert (exchange.timeouts, exchange.rx_bytes) == (1, 0)


def test_ack_nack_and_a_stray_byte():
    acked = requests.Request(TORQUE_ON_ACK, 1, Expect.ACK, 1)
    assert Exchange(acked).feed(b"\x07") == Reply(None, None)
    nack = Exchange(acked)
    assert nack.feed(b"\x08") == Failure(ReadOutcome.NACK, "servo answered NACK")
    assert nack.packet_errors == 1
    stray = Exchange(acked)
    assert stray.feed(b"\x55\x07") == Failure(ReadOutcome.MALFORMED, "expected ACK 07, got 55")
    echoed = Exchange(acked, echo=True)
    assert echoed.feed(TORQUE_ON_ACK) is NEED_MORE
    assert echoed.feed(b"\x07") == Reply(None, None)


def test_no_exchange_for_a_request_nobody_answers():
    with pytest.raises(ValueError, match="answered"):
        Exchange(requests.goal_positions({1: 0.0}))


def framer_reference(chunks: list[bytes]) -> tuple[str, tuple[int, int, int]]:
    """The bus's judgement of the present-block read as it always was (the framer on every
    chunk, then the servo, range and plausibility checks): the error kind and the tallies."""
    framer = p.Framer("reply")
    received = junk = checksums = packets = 0
    failure: str | None = None
    for chunk in chunks:
        received += len(chunk)
        for item in framer.feed(chunk):
            if isinstance(item, p.FrameError):
                if item.kind == "junk":
                    junk += len(item.data)
                    continue
                if item.kind == "checksum":
                    checksums += 1
                    failure = "checksum"
                else:
                    packets += 1
                    failure = "packet"
                continue
            assert isinstance(item, p.ReplyPacket)
            fields = item.fields()
            if (
                item.servo_id == 1
                and (item.address, len(item.data)) == (42, 18)
                and Limits().problem(fields) is None
            ):
                return "ok", (junk, checksums, packets)
            packets += 1
            failure = "packet"
        if failure is not None and received >= 26:
            break
    kind = failure or ("short_read" if received else "timeout")
    return kind, (junk, checksums, packets)


def test_the_exchange_judges_as_the_framer_always_did():
    # Random streams of junk, corrupt, foreign and good packets, fed whole (the exchange's
    # one-piece path) or in random pieces: the verdict and the tallies are the framer's.
    rng = random.Random(7)
    pieces = [
        b"\xfd",
        b"\x00\xfd\x13\x37",
        POSITION_REPLY,
        PRESENT_REPLY_FROM_2,
        PRESENT_REPLY[:-1] + b"\x41",
        PRESENT_REPLY[:11],
        PRESENT_REPLY,
    ]
    for _ in range(500):
        stream = b"".join(rng.choice(pieces) for _ in range(rng.randint(1, 3)))
        cuts = sorted(rng.sample(range(1, len(stream)), min(len(stream) - 1, rng.randint(0, 6))))
        chunks = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True)]
        for split in ([stream], chunks):
            exchange = Exchange(present_request())
            event: Reply | Failure | object = NEED_MORE
            for chunk in split:
                event = exchange.feed(chunk)
                if event is not NEED_MORE:
                    break
            if event is NEED_MORE:
                event = exchange.end()
            assert isinstance(event, Reply | Failure)
            kind = "ok" if isinstance(event, Reply) else event.outcome.error
            tallies = (exchange.junk_bytes, exchange.checksum_errors, exchange.packet_errors)
            assert (kind, tallies) == framer_reference(split), stream.hex(" ")
