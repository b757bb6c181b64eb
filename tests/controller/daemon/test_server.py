"""The socket API with a fake handler: framing, errors, ordering, watchers, binding, cleanup.

Sockets live in short directories under /tmp (AF_UNIX paths are limited to 107 bytes, and
pytest's tmp_path can be longer than that).
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import json
import os
import shutil
import socket
import stat
import tempfile
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog
import structlog.testing

from controller.daemon import paths
from controller.daemon import server as server_module
from controller.daemon.server import (
    AlreadyRunningError,
    ControlServer,
    SocketPathError,
)
from wormcore.wire import MAX_LINE_BYTES, CommandError, ErrorCode, encode_line

COMMANDS = ("echo", "refuse", "crash", "sleep", "status", "big", "nan", "unjsonable")
READ_TIMEOUT_S = 5.0


async def fake_handler(cmd: str, args: dict[str, Any]) -> Any:
    if cmd == "echo":
        return {"args": args}
    if cmd == "refuse":
        raise CommandError(ErrorCode.REFUSED, "the robot is immobile:\nsegments 2 and 3 failed")
    if cmd == "crash":
        raise RuntimeError("boom\nsecond line")
    if cmd == "sleep":
        await asyncio.sleep(args["s"])
        return args.get("tag")
    if cmd == "big":
        return "x" * 60_000
    if cmd == "nan":
        return {"value": float("nan"), "ok": 1.5}
    if cmd == "unjsonable":
        return {"value": object()}
    return {"state": "idle"}


@pytest.fixture
def sock_path() -> Iterator[Path]:
    directory = tempfile.mkdtemp(prefix="wormd-", dir="/tmp")
    yield Path(directory) / "w.sock"
    shutil.rmtree(directory, ignore_errors=True)


def is_there(path: Path) -> bool:
    return path.exists()


def run(coro: Any) -> Any:
    return asyncio.run(coro)


@contextlib.asynccontextmanager
async def serving(path: Path, **kwargs: Any) -> AsyncIterator[ControlServer]:
    server = ControlServer(path, fake_handler, COMMANDS, {"sim": True}, **kwargs)
    await server.start()
    try:
        yield server
    finally:
        await server.close()


class Client:
    """A raw line client for the tests."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer
        self.hello: dict[str, Any] = {}

    @classmethod
    async def connect(cls, path: Path, read_hello: bool = True) -> Client:
        reader, writer = await asyncio.open_unix_connection(path, limit=4 * MAX_LINE_BYTES)
        client = cls(reader, writer)
        if read_hello:
            client.hello = await client.recv()
        return client

    async def send(self, obj: Any) -> None:
        data = obj if isinstance(obj, bytes) else json.dumps(obj).encode() + b"\n"
        self.writer.write(data)
        await self.writer.drain()

    async def recv(self) -> dict[str, Any]:
        line = await asyncio.wait_for(self.reader.readline(), READ_TIMEOUT_S)
        assert line.endswith(b"\n"), f"connection ended: {line!r}"
        obj = json.loads(line)
        assert isinstance(obj, dict)
        return obj

    async def call(self, obj: Any) -> dict[str, Any]:
        await self.send(obj)
        return await self.recv()

    async def at_eof(self) -> bool:
        """True once the server closed the connection (reading whatever is left)."""
        try:
            while await asyncio.wait_for(self.reader.read(1 << 16), READ_TIMEOUT_S):
                pass
        except ConnectionResetError:
            return True
        return True

    async def close(self) -> None:
        self.writer.close()
        with contextlib.suppress(OSError):
            await self.writer.wait_closed()


# ---- requests and replies ------------------------------------------------------------------


def test_hello_comes_first(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path):
            client = await Client.connect(sock_path)
            assert client.hello["event"] == "hello"
            assert client.hello["version"] == 1
            assert client.hello["pid"] == os.getpid()
            assert client.hello["sim"] is True
            assert "watch" in client.hello["commands"]
            assert set(COMMANDS) <= set(client.hello["commands"])
            await client.close()

    run(scenario())


def test_hello_from_a_function_cannot_override_event_or_version(sock_path: Path) -> None:
    async def scenario() -> None:
        fields = {"event": "nope", "version": 99, "robot": "worm-1"}
        server = ControlServer(sock_path, fake_handler, COMMANDS, lambda: fields)
        await server.start()
        client = await Client.connect(sock_path)
        assert client.hello["event"] == "hello"
        assert client.hello["version"] == 1
        assert client.hello["robot"] == "worm-1"
        await client.close()
        await server.close()

    run(scenario())


@pytest.mark.parametrize("request_id", [7, "abc", None, {"nested": [1, 2]}])
def test_reply_echoes_the_id(sock_path: Path, request_id: Any) -> None:
    async def scenario() -> None:
        async with serving(sock_path):
            client = await Client.connect(sock_path)
            reply = await client.call({"id": request_id, "cmd": "echo", "args": {"a": 1}})
            assert reply == {"id": request_id, "ok": True, "result": {"args": {"a": 1}}}
            await client.close()

    run(scenario())


def test_absent_id_and_args_are_null_and_empty(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path):
            client = await Client.connect(sock_path)
            assert await client.call({"cmd": "echo"}) == {
                "id": None,
                "ok": True,
                "result": {"args": {}},
            }
            reply = await client.call({"id": 2, "cmd": "echo", "args": None})
            assert reply["result"] == {"args": {}}
            await client.close()

    run(scenario())


@pytest.mark.parametrize(
    ("line", "code", "request_id"),
    [
        (b"{not json\n", ErrorCode.BAD_JSON, None),
        (b'{"id": 1, "cmd": "echo"\n', ErrorCode.BAD_JSON, None),
        (b"\xff\xfe{}\n", ErrorCode.BAD_JSON, None),
        (b'{"id": 1, "cmd": "\xc3("}\n', ErrorCode.BAD_JSON, None),
        (b"[" * 5000 + b"\n", ErrorCode.BAD_JSON, None),
        (b'[{"cmd": "echo"}]\n', ErrorCode.BAD_REQUEST, None),
        (b"42\n", ErrorCode.BAD_REQUEST, None),
        (b'"status"\n', ErrorCode.BAD_REQUEST, None),
        (b"null\n", ErrorCode.BAD_REQUEST, None),
        (b'{"id": 3}\n', ErrorCode.BAD_REQUEST, 3),
        (b'{"id": 4, "cmd": 5}\n', ErrorCode.BAD_REQUEST, 4),
        (b'{"id": 5, "cmd": ""}\n', ErrorCode.BAD_REQUEST, 5),
        (b'{"id": 6, "cmd": "echo", "args": [1]}\n', ErrorCode.BAD_REQUEST, 6),
        (b'{"id": 7, "cmd": "echo", "args": "x"}\n', ErrorCode.BAD_REQUEST, 7),
        (b'{"id": 8, "cmd": "fly"}\n', ErrorCode.UNKNOWN_COMMAND, 8),
    ],
)
def test_bad_input_gets_an_error_and_the_connection_stays(
    sock_path: Path, line: bytes, code: str, request_id: Any
) -> None:
    async def scenario() -> None:
        async with serving(sock_path) as server:
            client = await Client.connect(sock_path)
            reply = await client.call(line)
            assert reply["ok"] is False
            assert reply["id"] == request_id
            assert reply["error"]["code"] == code
            assert "\n" not in reply["error"]["message"]
            assert reply["error"]["message"]
            again = await client.call({"id": "next", "cmd": "status"})
            assert again == {"id": "next", "ok": True, "result": {"state": "idle"}}
            assert server.stats()["errors"] == {code: 1}
            await client.close()

    run(scenario())


def test_unknown_command_lists_the_known_ones(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path):
            client = await Client.connect(sock_path)
            reply = await client.call({"id": 1, "cmd": "fly"})
            message = reply["error"]["message"]
            assert "'fly'" in message
            for name in (*COMMANDS, "watch"):
                assert name in message
            await client.close()

    run(scenario())


def test_blank_lines_are_ignored(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path):
            client = await Client.connect(sock_path)
            reply = await client.call(b'\n  \r\n{"id": 1, "cmd": "status"}\r\n')
            assert reply["id"] == 1
            assert reply["ok"] is True
            await client.close()

    run(scenario())


def test_command_error_becomes_its_code_and_one_line(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path):
            client = await Client.connect(sock_path)
            reply = await client.call({"id": 9, "cmd": "refuse"})
            assert reply == {
                "id": 9,
                "ok": False,
                "error": {
                    "code": ErrorCode.REFUSED,
                    "message": "the robot is immobile: segments 2 and 3 failed",
                },
            }
            await client.close()

    run(scenario())


def test_a_handler_bug_is_internal_logged_and_the_server_goes_on(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path) as server:
            client = await Client.connect(sock_path)
            with structlog.testing.capture_logs() as logs:
                reply = await client.call({"id": 1, "cmd": "crash"})
            assert reply["ok"] is False
            assert reply["error"]["code"] == ErrorCode.INTERNAL
            assert "RuntimeError: boom" in reply["error"]["message"]
            assert "second line" not in reply["error"]["message"]
            failures = [e for e in logs if e["log_level"] == "error"]
            assert failures
            assert failures[0]["cmd"] == "crash"
            assert failures[0].get("exc_info")
            assert (await client.call({"id": 2, "cmd": "status"}))["ok"] is True
            other = await Client.connect(sock_path)
            assert (await other.call({"id": 3, "cmd": "status"}))["ok"] is True
            assert server.stats()["errors"] == {ErrorCode.INTERNAL: 1}
            await client.close()
            await other.close()

    run(scenario())


def test_results_json_cannot_carry(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path):
            client = await Client.connect(sock_path)
            reply = await client.call({"id": 1, "cmd": "nan"})
            assert reply["result"] == {"value": None, "ok": 1.5}
            reply = await client.call({"id": 2, "cmd": "unjsonable"})
            assert reply["id"] == 2
            assert reply["error"]["code"] == ErrorCode.INTERNAL
            assert (await client.call({"id": 3, "cmd": "status"}))["ok"] is True
            await client.close()

    run(scenario())


def test_one_clients_requests_are_answered_in_order(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path):
            client = await Client.connect(sock_path)
            pipelined = b"".join(
                encode_line({"id": k, "cmd": "sleep", "args": {"s": s, "tag": k}})
                for k, s in enumerate([0.05, 0.0, 0.02])
            )
            await client.send(pipelined)
            replies = [await client.recv() for _ in range(3)]
            assert [r["id"] for r in replies] == [0, 1, 2]
            assert [r["result"] for r in replies] == [0, 1, 2]
            await client.close()

    run(scenario())


def test_fifty_clients_at_once_each_get_their_own_replies(sock_path: Path) -> None:
    async def one(n: int) -> list[Any]:
        client = await Client.connect(sock_path)
        got = []
        for k in range(3):
            tag = f"{n}-{k}"
            reply = await client.call(
                {"id": tag, "cmd": "sleep", "args": {"s": (n % 7) * 0.002, "tag": tag}}
            )
            got.append((reply["id"], reply["result"]))
        await client.close()
        return got

    async def scenario() -> None:
        async with serving(sock_path) as server:
            results = await asyncio.gather(*(one(n) for n in range(50)))
            for n, got in enumerate(results):
                assert got == [(f"{n}-{k}", f"{n}-{k}") for k in range(3)]
            assert server.stats()["requests"] == 150
            assert server.stats()["connections"] == 50

    run(scenario())


def test_more_than_max_clients_are_told_busy(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path, max_clients=2) as server:
            first = await Client.connect(sock_path)
            second = await Client.connect(sock_path)
            third = await Client.connect(sock_path)  # the hello, then its first line is read
            reply = await third.call({"id": 7, "cmd": "status"})
            assert reply["ok"] is False and reply["id"] == 7
            assert reply["error"]["code"] == ErrorCode.BUSY
            assert "2 clients are connected, the limit is 2" in reply["error"]["message"]
            assert await third.at_eof()
            assert (await first.call({"id": 1, "cmd": "status"}))["ok"] is True
            await second.close()
            for _ in range(100):  # the server notices the departure
                if server.stats()["clients"] == 1:
                    break
                await asyncio.sleep(0.01)
            fourth = await Client.connect(sock_path)
            assert fourth.hello["event"] == "hello"
            for client in (first, third, fourth):
                await client.close()

    run(scenario())


# ---- line limits and departures --------------------------------------------------------------


def test_a_line_of_exactly_the_limit_is_accepted(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path):
            client = await Client.connect(sock_path)
            head = b'{"id": 1, "cmd": "status", "pad": "'
            tail = b'"}'
            line = head + b"x" * (MAX_LINE_BYTES - len(head) - len(tail)) + tail
            assert len(line) == MAX_LINE_BYTES
            reply = await client.call(line + b"\n")
            assert reply["id"] == 1
            assert reply["ok"] is True
            await client.close()

    run(scenario())


@pytest.mark.parametrize("newline", [False, True])
def test_an_oversized_line_closes_only_that_connection(sock_path: Path, newline: bool) -> None:
    async def scenario() -> None:
        async with serving(sock_path) as server:
            other = await Client.connect(sock_path)
            client = await Client.connect(sock_path)
            data = b'{"cmd": "status", "pad": "' + b"y" * (MAX_LINE_BYTES + 10)
            client.writer.write(data + (b'"}\n' if newline else b""))
            reply = await client.recv()
            assert reply["ok"] is False
            assert reply["error"]["code"] == ErrorCode.LINE_TOO_LONG
            assert await client.at_eof()
            assert (await other.call({"id": 1, "cmd": "status"}))["ok"] is True
            assert server.stats()["oversized_lines"] == 1
            await other.close()
            with contextlib.suppress(OSError):
                await client.close()

    run(scenario())


def test_a_client_leaving_mid_line_or_mid_reply_breaks_nothing(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path) as server:
            client = await Client.connect(sock_path)
            await client.send(b'{"id": 1, "cmd": "sta')
            await client.close()
            # leaves while its (large) reply is being written
            client = await Client.connect(sock_path)
            await client.send({"id": 2, "cmd": "big"})
            client.writer.transport.abort()
            # leaves while its handler is still running
            client = await Client.connect(sock_path)
            await client.send({"id": 3, "cmd": "sleep", "args": {"s": 0.05}})
            await client.close()
            await asyncio.sleep(0.1)
            survivor = await Client.connect(sock_path)
            assert (await survivor.call({"id": 4, "cmd": "status"}))["ok"] is True
            assert server.stats()["clients"] == 1
            await survivor.close()

    run(scenario())


def test_a_client_that_never_reads_its_replies_is_disconnected(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path, write_timeout_s=0.3) as server:
            hog = await Client.connect(sock_path)
            await hog.send(b"".join(encode_line({"id": k, "cmd": "big"}) for k in range(200)))
            for _ in range(300):
                if server.stats()["write_timeouts"]:
                    break
                await asyncio.sleep(0.01)
            assert server.stats()["write_timeouts"] == 1
            other = await Client.connect(sock_path)
            assert (await other.call({"id": 1, "cmd": "status"}))["ok"] is True
            await other.close()
            hog.writer.transport.abort()

    run(scenario())


# ---- watch ---------------------------------------------------------------------------------


def test_watch_streams_published_events_in_order(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path) as server:
            client = await Client.connect(sock_path)
            server.publish({"step": -1})  # nobody watches yet: goes nowhere
            reply = await client.call({"id": "w", "cmd": "watch"})
            assert reply == {"id": "w", "ok": True, "result": {"watching": True, "hz": None}}
            assert server.stats()["watchers"] == 1
            for step in range(20):
                server.publish({"state": "walking", "step": step})
            events = [await client.recv() for _ in range(20)]
            assert [e["step"] for e in events] == list(range(20))
            assert all(e["event"] == "telemetry" for e in events)
            await client.close()
            for _ in range(100):
                if server.stats()["watchers"] == 0:
                    break
                await asyncio.sleep(0.01)
            assert server.stats()["watchers"] == 0
            server.publish({"step": 99})  # the watcher left: nothing breaks

    run(scenario())


def test_requests_on_a_watching_connection_interleave_by_whole_lines(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path) as server:
            client = await Client.connect(sock_path)
            await client.call({"id": 0, "cmd": "watch"})

            async def publisher() -> None:
                for step in range(200):
                    server.publish({"step": step, "pad": "p" * 500})
                    await asyncio.sleep(0)

            task = asyncio.create_task(publisher())
            for k in range(1, 6):
                await client.send({"id": k, "cmd": "echo", "args": {"k": k}})
            lines: list[dict[str, Any]] = []
            while len(lines) < 205:
                lines.append(await client.recv())  # every line parses: no torn lines
            await task
            replies = [line for line in lines if "ok" in line]
            events = [line for line in lines if line.get("event") == "telemetry"]
            assert [r["id"] for r in replies] == [1, 2, 3, 4, 5]
            assert [e["step"] for e in events] == list(range(200))
            await client.close()

    run(scenario())


def test_a_watcher_that_never_reads_is_dropped_without_blocking_publish(sock_path: Path) -> None:
    assert not inspect.iscoroutinefunction(ControlServer.publish)

    async def scenario() -> None:
        async with serving(sock_path, watch_queue_lines=16, write_timeout_s=30.0) as server:
            slow = await Client.connect(sock_path)
            await slow.call({"id": 1, "cmd": "watch"})
            fast = await Client.connect(sock_path)
            await fast.call({"id": 1, "cmd": "watch"})
            count = 300
            received: list[int] = []

            async def read_fast() -> None:
                while len(received) < count:
                    received.append((await fast.recv())["step"])

            reader = asyncio.create_task(read_fast())
            longest_s = 0.0
            with structlog.testing.capture_logs() as logs:
                for step in range(count):
                    started = time.perf_counter()
                    server.publish({"step": step, "pad": "q" * 4000})
                    longest_s = max(longest_s, time.perf_counter() - started)
                    await asyncio.sleep(0.001)
            await asyncio.wait_for(reader, READ_TIMEOUT_S)
            assert received == list(range(count))
            stats = server.stats()
            assert stats["dropped_watchers"] == 1
            assert stats["watchers"] == 1
            assert longest_s < 0.5
            assert any(e["event"] == "dropped a slow watcher" for e in logs)
            assert await slow.at_eof()
            await slow.close()
            await fast.close()

    run(scenario())


def test_watch_hz_skips_events(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path) as server:
            client = await Client.connect(sock_path)
            reply = await client.call({"id": 1, "cmd": "watch", "args": {"hz": 1}})
            assert reply["result"] == {"watching": True, "hz": 1}
            for step in range(10):
                server.publish({"step": step})
            await client.send({"id": 2, "cmd": "status"})
            lines = [await client.recv(), await client.recv()]
            assert lines[0] == {"event": "telemetry", "step": 0}
            assert lines[1]["id"] == 2
            await client.close()

    run(scenario())


@pytest.mark.parametrize("args", [{"hz": 0}, {"hz": -2}, {"hz": "fast"}, {"hz": True}, {"x": 1}])
def test_watch_with_bad_args(sock_path: Path, args: dict[str, Any]) -> None:
    async def scenario() -> None:
        async with serving(sock_path) as server:
            client = await Client.connect(sock_path)
            reply = await client.call({"id": 1, "cmd": "watch", "args": args})
            assert reply["error"]["code"] == ErrorCode.BAD_ARGS
            assert server.stats()["watchers"] == 0
            await client.close()

    run(scenario())


def test_events_json_cannot_carry_never_raise(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path) as server:
            client = await Client.connect(sock_path)
            await client.call({"id": 1, "cmd": "watch"})
            server.publish({"bad": object()})
            server.publish({"speed_mm_s": float("inf")})
            server.publish({"event": "fault", "servo": 3})
            assert await client.recv() == {"event": "telemetry", "speed_mm_s": None}
            assert await client.recv() == {"event": "fault", "servo": 3}
            assert server.stats()["unencodable_events"] == 1
            await client.close()

    run(scenario())


# ---- binding and cleanup ---------------------------------------------------------------------


def test_socket_mode_and_created_directory(sock_path: Path) -> None:
    nested = sock_path.parent / "run" / "w.sock"

    async def scenario() -> None:
        async with serving(nested):
            assert stat.S_ISSOCK(os.lstat(nested).st_mode)
            assert stat.S_IMODE(os.lstat(nested).st_mode) == 0o660
            assert stat.S_IMODE(os.stat(nested.parent).st_mode) == 0o700
        assert not nested.exists()

    run(scenario())


def test_a_second_server_on_a_live_path_is_refused(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path):
            second = ControlServer(sock_path, fake_handler, COMMANDS, {})
            with pytest.raises(AlreadyRunningError) as caught:
                await second.start()
            message = str(caught.value)
            assert str(sock_path) in message
            assert f"pid {os.getpid()}" in message
            assert "\n" not in message
            client = await Client.connect(sock_path)  # the first one is untouched
            assert (await client.call({"id": 1, "cmd": "status"}))["ok"] is True
            await client.close()

    run(scenario())


def test_a_stale_socket_is_replaced(sock_path: Path) -> None:
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(sock_path))
    stale.close()
    assert stat.S_ISSOCK(os.lstat(sock_path).st_mode)

    async def scenario() -> None:
        async with serving(sock_path):
            client = await Client.connect(sock_path)
            assert (await client.call({"id": 1, "cmd": "status"}))["ok"] is True
            await client.close()

    run(scenario())


def test_a_regular_file_at_the_path_is_refused_and_kept(sock_path: Path) -> None:
    sock_path.write_text("precious\n")

    async def scenario() -> None:
        server = ControlServer(sock_path, fake_handler, COMMANDS, {})
        with pytest.raises(SocketPathError, match="not a socket"):
            await server.start()

    run(scenario())
    assert sock_path.read_text() == "precious\n"


def test_close_unlinks_only_its_own_socket(sock_path: Path) -> None:
    def replace_with_a_file() -> None:
        os.unlink(sock_path)
        with open(sock_path, "w") as file:
            file.write("someone else's\n")

    async def scenario() -> None:
        server = ControlServer(sock_path, fake_handler, COMMANDS, {})
        await server.start()
        assert is_there(sock_path)
        await server.close()
        assert not is_there(sock_path)
        await server.close()  # twice is harmless

        server = ControlServer(sock_path, fake_handler, COMMANDS, {})
        await server.start()
        replace_with_a_file()
        await server.close()

    run(scenario())
    assert sock_path.read_text() == "someone else's\n"


def test_close_disconnects_clients_and_watchers(sock_path: Path) -> None:
    async def scenario() -> None:
        server = ControlServer(sock_path, fake_handler, COMMANDS, {})
        await server.start()
        watcher = await Client.connect(sock_path)
        await watcher.call({"id": 1, "cmd": "watch"})
        busy = await Client.connect(sock_path)
        await busy.send({"id": 1, "cmd": "sleep", "args": {"s": 30}})
        await asyncio.sleep(0.05)
        await asyncio.wait_for(server.close(), READ_TIMEOUT_S)
        assert await watcher.at_eof()
        assert await busy.at_eof()
        assert server.stats()["clients"] == 0
        await watcher.close()
        await busy.close()

    run(scenario())


def test_unsafe_or_impossible_paths_are_refused(sock_path: Path) -> None:
    shared = sock_path.parent / "shared"
    shared.mkdir()
    shared.chmod(0o777)  # anyone could swap the socket
    too_long = sock_path.parent / ("d" * 120) / "w.sock"

    async def scenario() -> None:
        for path, words in ((shared / "w.sock", "unsafe"), (too_long, "at most 107")):
            server = ControlServer(path, fake_handler, COMMANDS, {})
            with pytest.raises(SocketPathError, match=words):
                await server.start()

    run(scenario())


def test_a_directory_in_tmp_must_be_ours_alone() -> None:
    directory = Path(tempfile.mkdtemp(prefix="wormd-", dir="/tmp"))  # like /tmp/wormd-<uid>
    try:
        directory.chmod(0o770)

        async def refused() -> None:
            server = ControlServer(directory / "w.sock", fake_handler, COMMANDS, {})
            with pytest.raises(SocketPathError, match="shared directory /tmp"):
                await server.start()

        run(refused())
        if os.getuid() == 0:  # someone else's directory, even if private
            directory.chmod(0o700)
            os.chown(directory, 54321, -1)
            run(refused())
            os.chown(directory, 0, -1)
        directory.chmod(0o700)

        async def accepted() -> None:
            async with serving(directory / "w.sock"):
                pass

        run(accepted())
    finally:
        shutil.rmtree(directory, ignore_errors=True)


def test_constructor_checks_its_limits(sock_path: Path) -> None:
    with pytest.raises(ValueError, match="max_clients"):
        ControlServer(sock_path, fake_handler, COMMANDS, {}, max_clients=0)
    with pytest.raises(ValueError, match="watch_queue_lines"):
        ControlServer(sock_path, fake_handler, COMMANDS, {}, watch_queue_lines=0)


# ---- the daemon's default paths --------------------------------------------------------------


def test_default_socket_path_order() -> None:
    uid = os.getuid()
    env = {
        "WORMD_SOCKET": "/x/w.sock",
        "RUNTIME_DIRECTORY": "/run/wormd:/run/other",
        "XDG_RUNTIME_DIR": "/run/user/1000",
    }
    assert paths.default_socket_path(env) == Path("/x/w.sock")
    del env["WORMD_SOCKET"]
    assert paths.default_socket_path(env) == Path("/run/wormd/wormd.sock")
    del env["RUNTIME_DIRECTORY"]
    assert paths.default_socket_path(env) == Path("/run/user/1000/wormd/wormd.sock")
    env["XDG_RUNTIME_DIR"] = "relative/dir"  # not absolute: ignored, as XDG says
    assert paths.default_socket_path(env) == Path(f"/tmp/wormd-{uid}/wormd.sock")
    assert paths.default_socket_path({}) == Path(f"/tmp/wormd-{uid}/wormd.sock")


def test_default_state_dir_order(monkeypatch: pytest.MonkeyPatch) -> None:
    env = {"STATE_DIRECTORY": "/var/lib/wormd", "XDG_STATE_HOME": "/home/u/.state"}
    assert paths.default_state_dir(env) == Path("/var/lib/wormd")
    del env["STATE_DIRECTORY"]
    assert paths.default_state_dir(env) == Path("/home/u/.state/wormd")
    monkeypatch.setenv("HOME", "/home/someone")
    assert paths.default_state_dir({}) == Path("/home/someone/.local/state/wormd")


# ---- limits on clients ------------------------------------------------------------------------


def test_an_estop_gets_through_when_every_slot_is_taken(sock_path: Path) -> None:
    calls: list[str] = []

    async def handler(cmd: str, args: dict[str, Any]) -> Any:
        calls.append(cmd)
        return {"state": "estop", "torque": "off"}

    async def scenario() -> None:
        server = ControlServer(sock_path, handler, ("status", "estop"), {}, max_clients=2)
        await server.start()
        try:
            holders = [await Client.connect(sock_path) for _ in range(2)]
            late = await Client.connect(sock_path)
            reply = await late.call({"id": "stop!", "cmd": "estop"})
            assert reply == {
                "id": "stop!",
                "ok": True,
                "result": {"state": "estop", "torque": "off"},
            }
            assert calls == ["estop"]
            assert await late.at_eof()
            other = await Client.connect(sock_path)
            assert (await other.call({"id": 2, "cmd": "status"}))["error"]["code"] == "busy"
            assert calls == ["estop"]  # only an estop is carried out for a client over the limit
            for client in [*holders, other]:
                await client.close()
        finally:
            await server.close()

    run(scenario())


def test_a_silent_client_over_the_limit_is_told_busy_after_a_moment(
    sock_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(server_module, "BUSY_READ_S", 0.1)

    async def scenario() -> None:
        async with serving(sock_path, max_clients=1):
            holder = await Client.connect(sock_path)
            late = await Client.connect(sock_path)
            reply = await asyncio.wait_for(late.recv(), 2.0)
            assert reply["error"]["code"] == ErrorCode.BUSY
            await holder.close()

    run(scenario())


def test_one_user_cannot_take_every_slot(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path, max_clients=8, max_clients_per_uid=2) as server:
            mine = [await Client.connect(sock_path) for _ in range(2)]
            third = await Client.connect(sock_path)
            reply = await third.call({"id": 1, "cmd": "status"})
            assert reply["error"]["code"] == ErrorCode.BUSY
            assert (
                f"user {os.getuid()} has 2 connections, the limit per user is 2"
                in (reply["error"]["message"])
            )
            assert server.stats()["clients"] == 2
            for client in mine:
                await client.close()

    run(scenario())


def test_an_idle_client_is_disconnected_but_a_watcher_is_not(sock_path: Path) -> None:
    async def scenario() -> None:
        async with serving(sock_path, idle_timeout_s=0.2) as server:
            idle = await Client.connect(sock_path)
            watcher = await Client.connect(sock_path)
            assert (await watcher.call({"id": 1, "cmd": "watch"}))["ok"] is True
            partial = await Client.connect(sock_path)
            await partial.send(b'{"id": 2, "cmd": "sta')  # never finished
            assert await asyncio.wait_for(idle.at_eof(), 2.0)
            assert await asyncio.wait_for(partial.at_eof(), 2.0)
            await asyncio.sleep(0.3)
            assert server.stats()["clients"] == 1  # the watcher stays
            assert server.stats()["idle_timeouts"] == 2
            await watcher.close()

    run(scenario())


def test_a_command_that_changes_the_robot_is_logged_with_its_sender(sock_path: Path) -> None:
    async def scenario() -> list[Any]:
        with structlog.testing.capture_logs() as logs:
            async with serving(sock_path):
                client = await Client.connect(sock_path)
                await client.call({"id": 1, "cmd": "status"})
                await client.call({"id": 2, "cmd": "echo", "args": {"x": 1}})
                await client.close()
        return logs

    logs = run(scenario())
    commands = [entry for entry in logs if entry["event"] == "command"]
    assert [entry["cmd"] for entry in commands] == ["echo"]  # status only looks
    assert commands[0]["args"] == {"x": 1}
    assert commands[0]["peer_uid"] == os.getuid() and commands[0]["peer_pid"] == os.getpid()
