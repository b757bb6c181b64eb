"""The daemon's local socket API: newline-delimited JSON requests, replies and telemetry.

The wire format (DESIGN.md, "Interfaces"): a Unix stream socket; UTF-8 JSON, one object per
line, at most :data:`MAX_LINE_BYTES` bytes a line not counting the newline.

- On connect the server sends ``{"event": "hello", "version": 1, "pid": ..., "commands": [...],
  ...}`` (plus the daemon's own hello fields).
- A request is ``{"id": <any JSON>, "cmd": "<name>", "args": {...}}``. ``id`` is optional and
  echoed (null when absent); ``args`` is optional (absent or null means ``{}``); other keys are
  ignored. Blank lines are ignored, and so is a last line cut short by the client leaving.
- The reply is ``{"id": ..., "ok": true, "result": ...}`` or
  ``{"id": ..., "ok": false, "error": {"code": "...", "message": "..."}}``. One client's requests
  are answered one at a time, in order.
- ``watch`` (answered by the server itself, args ``{"hz": number > 0}`` optional) replies
  ``{"watching": true, "hz": ...}`` and from then on every event given to
  :meth:`ControlServer.publish` is streamed to that client as one line
  (``{"event": "telemetry", ...}``), at most ``hz`` times a second if asked, until it leaves. The
  client may keep sending requests on the same connection: replies and events interleave, always
  as whole lines.

Error codes (:class:`~wormcore.wire.ErrorCode`): ``bad_json`` (not UTF-8 or not JSON),
``bad_request`` (not an object, no or non-string ``cmd``, ``args`` not an object),
``unknown_command`` (the message lists the known ones), the handlers' own (``bad_args``,
``refused``, ``not_sim``, ``sim_unreachable``, raised as :class:`~wormcore.wire.CommandError`),
``internal`` (a handler bug: logged with its traceback, the daemon keeps serving),
``line_too_long`` (then the connection is closed), ``busy`` (more than ``max_clients``
connections: the newcomer gets this one line and is closed) and ``forbidden`` for a command the
client's role may not send (:data:`ROLE_REFUSAL_CODE`).

Roles (:class:`Roles`, the config's ``socket.operator_group`` and ``socket.observer_group``):
the socket file's permissions decide who may connect; the role decides what a connection may
send. Without an operator group every client is an operator (the socket's permissions alone
decide, as before roles existed). With one, a client is an *operator* (every command) when its
uid is 0 or the daemon's own, or it is in the operator group (the gid SO_PEERCRED reports, the
user's primary group, or the group's member list); else an *observer* (:data:`OBSERVER_COMMANDS`:
status, watch, gaits, estop) when it is in the observer group; else an *outsider*, which may send
only ``estop``. ``estop`` is never refused for a role and never waits for a group lookup: whoever
can reach the robot's socket must be able to stop it. The role is looked up once per connection,
at its first command that needs it, in a thread of its own (a slow name service stalls neither
the control loop nor an estop); a lookup that fails or takes longer than
:data:`ROLE_LOOKUP_TIMEOUT_S` counts as an outsider's for that command (fail closed) and is tried
again at the next one. Every refusal is logged at info with the client's uid and pid. The hello
line goes to every connection, whatever its role (it lists every command the daemon knows).

Nothing a client does can stall the daemon: replies are written with a per-client timeout (a
client that stops reading is disconnected), and :meth:`ControlServer.publish` never waits: it
encodes an event once and puts the bytes into each watcher's bounded queue; a watcher whose queue
is full is disconnected and counted.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import grp
import json
import math
import os
import pwd
import socket
import stat
import struct
import time
from collections.abc import Awaitable, Callable, Collection, Mapping
from concurrent.futures import ThreadPoolExecutor
from enum import StrEnum
from pathlib import Path
from typing import Any, Final, TypeAlias

import structlog

from wormcore.errors import WormdError
from wormcore.wire import (
    MAX_LINE_BYTES,
    MAX_SOCKET_PATH_BYTES,
    CommandError,
    ErrorCode,
    encode_line,
    error_reply,
)

log = structlog.get_logger(__name__)

PROTOCOL_VERSION: Final = 1
#: How long a client may leave a reply or telemetry unread before it is disconnected.
WRITE_TIMEOUT_S: Final = 5.0
#: How long start() waits for whatever holds an existing socket path to answer.
PROBE_TIMEOUT_S: Final = 1.0
#: How long closing a connection may wait for its last bytes to leave.
CLOSE_TIMEOUT_S: Final = 1.0

#: The command the server answers itself.
WATCH: Final = "watch"
#: Commands that only look: not logged as they come (every other one is, with its sender).
OBSERVING: Final = frozenset({"status", "gaits", WATCH})
#: The command a client over a connection limit still gets answered.
ESTOP: Final = "estop"
#: How long a client over a limit has to send its first line (an estop is carried out).
BUSY_READ_S: Final = 1.0
#: What an observer may send (in the order refusals list them); an outsider only ``estop``.
OBSERVER_COMMANDS: Final = (ESTOP, "status", WATCH, "gaits", "profile")
#: How long looking up a client's groups may take before the command counts as an outsider's.
ROLE_LOOKUP_TIMEOUT_S: Final = 2.0
#: The code of a command refused for the client's role. ``wormcore.wire.ErrorCode`` has no code
#: of its own for that yet (a ``FORBIDDEN = "forbidden"`` would be one); until it has, this is
#: ``refused``, told apart from a refusal by the robot's state by its message.
ROLE_REFUSAL_CODE: Final = ErrorCode.FORBIDDEN


class AlreadyRunningError(WormdError):
    """Another daemon answers on the socket path."""


class SocketPathError(WormdError):
    """The socket path cannot be used: not a socket, unsafe directory, too long, cannot bind."""


#: ``await handler(cmd, args)`` returns the JSON-able result or raises :class:`CommandError`.
Handler: TypeAlias = Callable[[str, dict[str, Any]], Awaitable[Any]]
#: The daemon's extra hello fields, or a function returning them at each connect.
HelloFields: TypeAlias = Callable[[], Mapping[str, Any]] | Mapping[str, Any]


class _ClientGoneError(Exception):
    """The connection is over (closed, reset, or the client stopped reading)."""


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    return "an object"


class _Client:
    """One connection: its streams and, once it asked to watch, its telemetry queue."""

    def __init__(
        self, number: int, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        self.number = number
        self.reader = reader
        self.writer = writer
        self.task: asyncio.Task[Any] | None = None
        self.queue: asyncio.Queue[bytes] | None = None
        self.sender: asyncio.Task[None] | None = None
        self.interval_s = 0.0  # 0: every event
        self.next_due_s = 0.0
        self.uid: int | None = None  # the connecting process's (SO_PEERCRED)
        self.peer: dict[str, int] = {}
        self.credentials: PeerCredentials | None = None
        self.role: Role | None = None  # looked up at the first command that needs it


@dataclasses.dataclass(frozen=True)
class PeerCredentials:
    """Who is at the other end of a connection, as the kernel saw it when it connected."""

    pid: int
    uid: int
    gid: int  # the effective gid at connect time: usually the user's primary group

    def log_fields(self) -> dict[str, int]:
        return {"peer_pid": self.pid, "peer_uid": self.uid}


#: The credentials of a connection's peer, or None when they cannot be had.
PeerOf: TypeAlias = Callable[[asyncio.StreamWriter], PeerCredentials | None]


def peer_credentials(writer: asyncio.StreamWriter) -> PeerCredentials | None:
    """The connecting process (Linux SO_PEERCRED), for the logs and the role."""
    sock = writer.get_extra_info("socket")
    if sock is None or not hasattr(socket, "SO_PEERCRED"):
        return None
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    except OSError:
        return None
    pid, uid, gid = struct.unpack("3i", raw)
    return PeerCredentials(pid=pid, uid=uid, gid=gid)


class Role(StrEnum):
    """What a connection may send (see the module docstring)."""

    OPERATOR = "operator"  # every command
    OBSERVER = "observer"  # OBSERVER_COMMANDS
    OUTSIDER = "outsider"  # estop only


#: ``grp.getgrnam`` and ``pwd.getpwuid``, or fakes of them (both raise KeyError for no such entry).
GroupLookup: TypeAlias = Callable[[str], grp.struct_group]
UserLookup: TypeAlias = Callable[[int], pwd.struct_passwd]


@dataclasses.dataclass(frozen=True)
class Roles:
    """Which group is which role; the default (no groups) makes every client an operator.

    ``operator_group`` and ``observer_group`` are group names (the config's ``socket`` keys;
    the config checks that they exist); ``daemon_uid`` is an operator like root (the daemon's
    own user may always drive it). ``getgrnam`` and ``getpwuid`` are the machine's group and
    user database, replaceable so that tests need no real groups. Groups are looked up at each
    role lookup, not once, so that a user added to a group gets the role at their next connection
    without restarting the daemon.
    """

    operator_group: str | None = None
    observer_group: str | None = None
    daemon_uid: int = dataclasses.field(default_factory=os.getuid)
    getgrnam: GroupLookup = grp.getgrnam
    getpwuid: UserLookup = pwd.getpwuid

    def __post_init__(self) -> None:
        if self.observer_group is not None and self.operator_group is None:
            raise ValueError(
                "an observer group needs an operator group: without one every client is an operator"
            )
        if self.observer_group is not None and self.observer_group == self.operator_group:
            raise ValueError(f"group {self.observer_group!r} cannot be both operator and observer")

    def needs_lookup(self, peer: PeerCredentials | None) -> bool:
        """Whether :meth:`role_of` would consult the group database (which can be slow)."""
        return not (self.operator_group is None or peer is None or peer.uid in self._superusers)

    @property
    def _superusers(self) -> tuple[int, int]:
        return (0, self.daemon_uid)

    def role_of(self, peer: PeerCredentials | None) -> Role:
        """The role of a connection's peer. An unknown peer (no credentials) is an outsider
        when there is an operator group: what cannot be checked is not trusted."""
        if self.operator_group is None:
            return Role.OPERATOR
        if peer is None:
            return Role.OUTSIDER
        if peer.uid in self._superusers:
            return Role.OPERATOR
        try:
            user: pwd.struct_passwd | None = self.getpwuid(peer.uid)
        except KeyError:
            user = None  # a uid with no passwd entry (a container's): only its gid counts
        if self._is_member(self.operator_group, peer, user):
            return Role.OPERATOR
        if self.observer_group is not None and self._is_member(self.observer_group, peer, user):
            return Role.OBSERVER
        return Role.OUTSIDER

    def _is_member(
        self, group_name: str, peer: PeerCredentials, user: pwd.struct_passwd | None
    ) -> bool:
        """In the group by the gid it connected with, its primary group, or the member list
        (SO_PEERCRED tells only the one gid, not the process's supplementary groups)."""
        try:
            group = self.getgrnam(group_name)
        except KeyError:
            log.warning("a role's group no longer exists; it has no members", group=group_name)
            return False
        if peer.gid == group.gr_gid:
            return True
        return user is not None and (user.pw_gid == group.gr_gid or user.pw_name in group.gr_mem)

    def allowed(self, role: Role) -> frozenset[str] | None:
        """The commands ``role`` may send; None: all of them."""
        if role is Role.OPERATOR:
            return None
        return frozenset(OBSERVER_COMMANDS if role is Role.OBSERVER else (ESTOP,))

    def refusal(
        self, cmd: str, role: Role | None, peer: PeerCredentials | None, why: str = ""
    ) -> str:
        """Why ``cmd`` is refused to ``peer`` (role None: the lookup failed, ``why``), and what
        would be allowed: one line for the user, naming the groups to ask to be put in."""
        operators = repr(self.operator_group)
        who = f"uid {peer.uid}" if peer is not None else "this client"
        if role is Role.OBSERVER:
            return (
                f"{who} is an observer (group {self.observer_group!r}): {cmd!r} needs the "
                f"operator group {operators}; {', '.join(OBSERVER_COMMANDS)} are allowed"
            )
        if role is None:
            return (
                f"the groups of {who} could not be looked up ({why}): {cmd!r} needs the "
                f"operator group {operators}; only estop is allowed until they can be; try again"
            )
        if peer is None:
            return (
                f"wormd cannot tell who this client is (no peer credentials): {cmd!r} needs the "
                f"operator group {operators}; only estop is allowed"
            )
        if self.observer_group is None:
            return (
                f"{who} is not in the operator group {operators}: {cmd!r} needs it; "
                f"only estop is allowed"
            )
        needs = "one of them" if cmd in OBSERVER_COMMANDS else "the operator group"
        return (
            f"{who} is in neither the operator group {operators} nor the observer group "
            f"{self.observer_group!r}: {cmd!r} needs {needs}; only estop is allowed"
        )


class ControlServer:
    """The socket API of one daemon: accepts clients, dispatches requests, streams telemetry.

    ``handler`` answers every command in ``commands`` except ``watch``, which the server answers
    itself (it is always known). ``hello`` adds fields to the hello line (it cannot change
    ``event`` or ``version``). ``mode`` is the socket's permission bits; ``roles`` what each
    client may send (the default: everything). Use from one event loop: :meth:`publish` must be
    called in the loop's thread.
    """

    def __init__(
        self,
        path: Path,
        handler: Handler,
        commands: Collection[str],
        hello: HelloFields,
        mode: int = 0o660,
        max_clients: int = 64,
        watch_queue_lines: int = 256,
        *,
        write_timeout_s: float = WRITE_TIMEOUT_S,
        max_clients_per_uid: int | None = None,
        idle_timeout_s: float | None = None,
        roles: Roles | None = None,
        peer_of: PeerOf = peer_credentials,
    ) -> None:
        """``max_clients_per_uid``: connections one user may hold (None: ``max_clients``);
        ``idle_timeout_s``: a client that is not watching and sends no complete line for this
        long is disconnected (None: never); ``roles``: None is ``Roles()``, every client an
        operator; ``peer_of``: a connection's credentials (SO_PEERCRED; tests fake them)."""
        if max_clients < 1:
            raise ValueError(f"max_clients must be >= 1, got {max_clients}")
        if max_clients_per_uid is not None and max_clients_per_uid < 1:
            raise ValueError(f"max_clients_per_uid must be >= 1, got {max_clients_per_uid}")
        if idle_timeout_s is not None and not idle_timeout_s > 0:
            raise ValueError(f"idle_timeout_s must be > 0, got {idle_timeout_s}")
        if watch_queue_lines < 1:
            raise ValueError(f"watch_queue_lines must be >= 1, got {watch_queue_lines}")
        if not write_timeout_s > 0:
            raise ValueError(f"write_timeout_s must be > 0, got {write_timeout_s}")
        self.path = Path(path)
        self.mode = mode
        self.max_clients = max_clients
        self.max_clients_per_uid = max_clients_per_uid or max_clients
        self.idle_timeout_s = idle_timeout_s
        self.watch_queue_lines = watch_queue_lines
        self.write_timeout_s = write_timeout_s
        self._handler = handler
        self._hello = hello
        self._roles = roles if roles is not None else Roles()
        self._peer_of = peer_of
        self._lookups: ThreadPoolExecutor | None = None  # made at the first group lookup
        self._known = frozenset(commands) | {WATCH}
        self._server: asyncio.Server | None = None
        self._identity: tuple[int, int] | None = None  # (st_dev, st_ino) of the socket we bound
        self._closing = False
        self._clients: dict[_Client, None] = {}  # dicts keep connection order
        self._watchers: dict[_Client, None] = {}
        self._connections = 0
        self._requests = 0
        self._errors: collections.Counter[str] = collections.Counter()
        self._oversized_lines = 0
        self._dropped_watchers = 0
        self._write_timeouts = 0
        self._idle_timeouts = 0
        self._published = 0
        self._unencodable_events = 0
        self._refused_by_role = 0

    @property
    def roles(self) -> Roles:
        return self._roles

    @property
    def known_commands(self) -> frozenset[str]:
        return self._known

    # ---- binding -------------------------------------------------------------------------

    async def start(self) -> None:
        """Bind and listen. Raises AlreadyRunningError or SocketPathError."""
        if self._server is not None or self._closing:
            raise RuntimeError("a ControlServer can be started once")
        if len(os.fsencode(self.path)) > MAX_SOCKET_PATH_BYTES:
            raise SocketPathError(
                f"socket path {self.path} is {len(os.fsencode(self.path))} bytes; a Unix socket "
                f"path may have at most {MAX_SOCKET_PATH_BYTES}: choose a shorter --socket"
            )
        self._prepare_directory()
        await self._clear_path()
        sock = self._bind()
        try:
            self._server = await asyncio.start_unix_server(
                self._on_connect, sock=sock, limit=MAX_LINE_BYTES
            )
        except BaseException:
            sock.close()
            self._unlink_if_ours()
            raise
        log.info("socket API listening", path=str(self.path), mode=f"{self.mode:04o}")

    def _prepare_directory(self) -> None:
        """Create the socket's directory (0700) if missing; refuse one others can tamper with."""
        parent = Path(os.path.abspath(self.path)).parent
        try:
            st = os.stat(parent)
        except FileNotFoundError:
            try:
                parent.mkdir(mode=0o700, parents=True)
                os.chmod(parent, 0o700)
            except FileExistsError:
                pass  # made by someone else meanwhile: check it like any existing directory
            except OSError as exc:
                raise SocketPathError(
                    f"cannot create the socket directory {parent}: {exc.strerror}"
                ) from exc
            else:
                log.debug("created the socket directory", path=str(parent))
                return
            st = os.stat(parent)
        except OSError as exc:
            raise SocketPathError(f"cannot use the socket directory {parent}: {exc}") from exc
        if not stat.S_ISDIR(st.st_mode):
            raise SocketPathError(f"cannot use {parent} for the socket: it is not a directory")
        if st.st_mode & stat.S_IWOTH and not st.st_mode & stat.S_ISVTX:
            raise SocketPathError(
                f"unsafe socket directory {parent}: anyone may replace files in it "
                f"(mode {stat.S_IMODE(st.st_mode):04o}); choose another --socket"
            )
        # A directory inside a shared one such as /tmp (the /tmp/wormd-<uid> fallback) could
        # have been made by anyone, who could then swap the socket: it must be ours alone.
        try:
            shared = parent.parent != parent and os.stat(parent.parent).st_mode & stat.S_IWOTH
            own = os.lstat(parent)
        except OSError as exc:
            raise SocketPathError(f"cannot use the socket directory {parent}: {exc}") from exc
        if shared:
            uid = os.getuid()
            if stat.S_ISLNK(own.st_mode) or own.st_uid != uid or own.st_mode & 0o022:
                raise SocketPathError(
                    f"unsafe socket directory {parent}: it is in the shared directory "
                    f"{parent.parent}, so it must be a real directory owned by uid {uid} and "
                    f"writable only by it (remove it, or choose another --socket)"
                )

    async def _clear_path(self) -> None:
        """Make way for the socket: remove a stale one, refuse a live one or any other file."""
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise SocketPathError(
                f"{self.path} exists and is not a socket; refusing to replace it "
                f"(move it away or choose another --socket)"
            )
        try:
            reader, writer = await asyncio.wait_for(
                asyncio.open_unix_connection(self.path, limit=MAX_LINE_BYTES), PROBE_TIMEOUT_S
            )
        except FileNotFoundError:
            return  # removed meanwhile
        except ConnectionRefusedError:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
            log.info("removed a stale socket", path=str(self.path))
            return
        except TimeoutError:
            raise AlreadyRunningError(
                f"another process holds {self.path} (it accepts no connection); "
                f"stop it or choose another --socket"
            ) from None
        except OSError as exc:
            raise SocketPathError(
                f"cannot tell whether a daemon is running on {self.path}: {exc.strerror}"
            ) from exc
        pid = await self._probe_pid(reader)
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()
        who = f" (pid {pid})" if pid is not None else ""
        raise AlreadyRunningError(f"another wormd is running on {self.path}{who}")

    @staticmethod
    async def _probe_pid(reader: asyncio.StreamReader) -> int | None:
        try:
            line = await asyncio.wait_for(reader.readuntil(b"\n"), PROBE_TIMEOUT_S)
            hello = json.loads(line)
        except (TimeoutError, OSError, ValueError, asyncio.IncompleteReadError):
            return None
        pid = hello.get("pid") if isinstance(hello, dict) else None
        return pid if isinstance(pid, int) and not isinstance(pid, bool) else None

    def _bind(self) -> socket.socket:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            # The socket is born owner-only and only then opened up to `mode`: never wider,
            # even for an instant. umask is per process; the window is one system call.
            old_umask = os.umask(0o177)
            try:
                sock.bind(os.fspath(self.path))
            finally:
                os.umask(old_umask)
            st = os.stat(self.path)
            self._identity = (st.st_dev, st.st_ino)
            os.chmod(self.path, self.mode)
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            self._unlink_if_ours()
            raise SocketPathError(f"cannot bind the socket {self.path}: {exc.strerror}") from exc
        return sock

    def _unlink_if_ours(self) -> None:
        if self._identity is None:
            return
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if (st.st_dev, st.st_ino) == self._identity:
            os.unlink(self.path)
        else:
            log.warning("the socket path is no longer ours; leaving it", path=str(self.path))
        self._identity = None

    async def close(self) -> None:
        """Stop listening, disconnect every client, remove the socket (if still ours)."""
        if self._closing:
            return
        self._closing = True
        if self._server is not None:
            self._server.close()
        tasks = [client.task for client in self._clients if client.task is not None]
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)
        if self._server is not None:
            await self._server.wait_closed()
        if self._lookups is not None:
            self._lookups.shutdown(wait=False, cancel_futures=True)  # a stuck lookup is left
        self._unlink_if_ours()
        log.info("socket API closed", path=str(self.path))

    # ---- connections ---------------------------------------------------------------------

    async def _on_connect(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._closing:
            writer.transport.abort()
            return
        credentials = self._peer_of(writer)
        peer = credentials.log_fields() if credentials is not None else {}
        uid = peer.get("peer_uid")
        same_user = sum(1 for c in self._clients if uid is not None and c.uid == uid)
        if len(self._clients) >= self.max_clients or same_user >= self.max_clients_per_uid:
            if len(self._clients) >= self.max_clients:
                why = f"{len(self._clients)} clients are connected, the limit is {self.max_clients}"
            else:
                why = (
                    f"user {uid} has {same_user} connections, the limit per user is "
                    f"{self.max_clients_per_uid}"
                )
            await self._refuse_busy(reader, writer, why, peer)
            return
        self._connections += 1
        client = _Client(self._connections, reader, writer)
        client.uid = uid
        client.credentials = credentials
        client.task = asyncio.current_task()
        self._clients[client] = None
        log.debug("client connected", client=client.number, **peer)
        client.peer = peer
        try:
            await self._serve(client)
        except (_ClientGoneError, ConnectionError):
            pass
        except Exception:
            log.exception("client connection failed", client=client.number)
        finally:
            self._stop_watching(client)
            if client.sender is not None:
                await asyncio.wait([client.sender])  # let it finish its cancellation
            del self._clients[client]
            await self._close_writer(writer)
            log.debug("client disconnected", client=client.number)

    async def _refuse_busy(
        self,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        why: str,
        peer: dict[str, int],
    ) -> None:
        """A client over a limit: its first line is still read (briefly), and an estop in it is
        carried out and answered, so that estop always gets through; anything else is
        answered ``busy``. Then the connection is closed."""
        self._errors[ErrorCode.BUSY] += 1
        log.warning("refused a client: too many", why=why, **peer)
        reply = error_reply(None, ErrorCode.BUSY, f"wormd is busy: {why}; try again later")
        try:
            writer.write(self._hello_line())
            line = await asyncio.wait_for(reader.readuntil(b"\n"), BUSY_READ_S)
        except (TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, OSError):
            line = b""
        if line.strip():
            try:
                request = json.loads(line)
            except (ValueError, UnicodeDecodeError):
                request = None
            if isinstance(request, dict) and request.get("cmd") == ESTOP:
                self._requests += 1
                log.warning("estop from a client over the limit", **peer)
                reply, _ = await self._answer(line, peer)
            elif isinstance(request, dict):
                reply["id"] = request.get("id")
        with contextlib.suppress(OSError, ValueError):
            writer.write(self._encode_reply(reply))
        await self._close_writer(writer)

    async def _close_writer(self, writer: asyncio.StreamWriter) -> None:
        if not writer.is_closing():
            writer.close()
        try:
            await asyncio.wait_for(writer.wait_closed(), CLOSE_TIMEOUT_S)
        except (TimeoutError, OSError):
            writer.transport.abort()  # it would never flush: the client is not reading

    async def _serve(self, client: _Client) -> None:
        await self._send(client, self._hello_line())
        while True:
            try:
                timeout = None if client.queue is not None else self.idle_timeout_s
                line = await asyncio.wait_for(client.reader.readuntil(b"\n"), timeout)
            except TimeoutError:
                self._idle_timeouts += 1
                log.info(
                    "client idle; closing the connection",
                    client=client.number,
                    idle_timeout_s=self.idle_timeout_s,
                    **client.peer,
                )
                return
            except asyncio.IncompleteReadError as exc:
                if exc.partial.strip():
                    log.debug("client left in the middle of a line", client=client.number)
                return
            except asyncio.LimitOverrunError:
                # StreamReader raises this once the buffer holds more than `limit` bytes without
                # a newline (or the newline comes after that); it does not consume the buffer.
                self._oversized_lines += 1
                self._errors[ErrorCode.LINE_TOO_LONG] += 1
                log.warning("request line too long; closing the connection", client=client.number)
                message = f"request line longer than {MAX_LINE_BYTES} bytes; closing the connection"
                await self._send(
                    client, encode_line(error_reply(None, ErrorCode.LINE_TOO_LONG, message))
                )
                return
            if not line.strip():
                continue
            self._requests += 1
            reply, watch_interval_s = await self._answer(line, client.peer, client)
            data = self._encode_reply(reply)
            if client.writer.is_closing():
                raise _ClientGoneError
            client.writer.write(data)
            if watch_interval_s is not None:
                self._start_watching(client, watch_interval_s)  # after the reply, before events
            await self._drain(client)

    async def _send(self, client: _Client, data: bytes) -> None:
        if client.writer.is_closing():
            raise _ClientGoneError
        client.writer.write(data)
        await self._drain(client)

    async def _drain(self, client: _Client) -> None:
        try:
            await asyncio.wait_for(client.writer.drain(), self.write_timeout_s)
        except TimeoutError:
            self._write_timeouts += 1
            log.warning(
                "client is not reading its replies; closing the connection",
                client=client.number,
                timeout_s=self.write_timeout_s,
            )
            client.writer.transport.abort()
            raise _ClientGoneError from None

    def _hello_line(self) -> bytes:
        hello: dict[str, Any] = {
            "event": "hello",
            "version": PROTOCOL_VERSION,
            "pid": os.getpid(),
            "commands": sorted(self._known),
        }
        try:
            fields = self._hello() if callable(self._hello) else self._hello
            extra = {k: v for k, v in fields.items() if k not in ("event", "version")}
            return encode_line(hello | extra)
        except Exception:
            log.exception("the daemon's hello fields failed; sending a plain hello")
            return encode_line(hello)

    # ---- requests ------------------------------------------------------------------------

    async def _answer(
        self, line: bytes, peer: Mapping[str, int] | None = None, client: _Client | None = None
    ) -> tuple[dict[str, Any], float | None]:
        """The reply to one line, and the watch interval if it started watching. A command
        that can change the robot is logged at info with ``peer`` (the client's uid and pid).
        ``client``'s role decides what it may send (None: no check; a client over a limit is
        answered only an estop, which every role may send)."""
        try:
            text = line.decode("utf-8")
        except UnicodeDecodeError as exc:
            return self._error(
                None, ErrorCode.BAD_JSON, f"request is not UTF-8 (byte {exc.start})"
            ), None
        try:
            request = json.loads(text)
        except RecursionError:
            return self._error(
                None, ErrorCode.BAD_JSON, "request is not JSON: nested too deeply"
            ), None
        except ValueError as exc:
            return self._error(None, ErrorCode.BAD_JSON, f"request is not JSON: {exc}"), None
        if not isinstance(request, dict):
            message = (
                f'a request is a JSON object like {{"id": 1, "cmd": "status"}}, '
                f"got {_json_type(request)}"
            )
            return self._error(None, ErrorCode.BAD_REQUEST, message), None
        request_id = request.get("id")
        if "cmd" not in request:
            return self._error(request_id, ErrorCode.BAD_REQUEST, 'the request has no "cmd"'), None
        cmd = request["cmd"]
        if not isinstance(cmd, str) or not cmd:
            message = f'"cmd" must be a non-empty string, got {_json_type(cmd)}'
            return self._error(request_id, ErrorCode.BAD_REQUEST, message), None
        args = request.get("args")
        if args is None:
            args = {}
        elif not isinstance(args, dict):
            message = f'"args" must be a JSON object, got {_json_type(args)}'
            return self._error(request_id, ErrorCode.BAD_REQUEST, message), None
        if cmd not in self._known:
            message = f"unknown command {cmd!r}; known: {', '.join(sorted(self._known))}"
            return self._error(request_id, ErrorCode.UNKNOWN_COMMAND, message), None
        if client is not None and cmd != ESTOP:  # an estop never waits for a lookup
            refusal = await self._refusal(client, cmd)
            if refusal is not None:
                self._refused_by_role += 1
                return self._error(request_id, ROLE_REFUSAL_CODE, refusal), None
        if cmd == WATCH:
            return self._answer_watch(request_id, args)
        if cmd not in OBSERVING:
            log.info("command", cmd=cmd, args=args, **(peer or {}))
        try:
            result = await self._handler(cmd, args)
        except CommandError as exc:
            self._errors[exc.code] += 1
            return {"id": request_id, "ok": False, "error": exc.to_json()}, None
        except Exception as exc:
            log.exception("command handler failed", cmd=cmd)
            return self._internal(request_id, cmd, exc), None
        return {"id": request_id, "ok": True, "result": result}, None

    async def _refusal(self, client: _Client, cmd: str) -> str | None:
        """None when ``client``'s role may send ``cmd``, else the refusal's message (logged)."""
        why = ""
        if client.role is None:
            try:
                client.role = await self._role_of(client.credentials)
            except TimeoutError:
                why = f"no answer from the name service in {ROLE_LOOKUP_TIMEOUT_S:g} s"
            except Exception as exc:
                log.exception("looking up a client's groups failed", **client.peer)
                why = f"{type(exc).__name__}: {exc}"
            else:
                log.debug(
                    "client role",
                    client=client.number,
                    role=client.role.value,
                    gid=client.credentials.gid if client.credentials is not None else None,
                    **client.peer,
                )
        role = client.role
        allowed = self._roles.allowed(role) if role is not None else frozenset({ESTOP})
        if allowed is None or cmd in allowed:
            return None
        log.info(
            "command refused for the client's role",
            cmd=cmd,
            role=role.value if role is not None else "unknown",
            reason=why or None,
            **client.peer,
        )
        return self._roles.refusal(cmd, role, client.credentials, why)

    async def _role_of(self, credentials: PeerCredentials | None) -> Role:
        """The role, from the group database in a thread of its own when it is needed: one
        worker, so a hung name service ties up that thread only, never the loop's executor."""
        if not self._roles.needs_lookup(credentials):
            return self._roles.role_of(credentials)
        if self._lookups is None:
            self._lookups = ThreadPoolExecutor(max_workers=1, thread_name_prefix="wormd-roles")
        loop = asyncio.get_running_loop()
        lookup = loop.run_in_executor(self._lookups, self._roles.role_of, credentials)
        return await asyncio.wait_for(lookup, ROLE_LOOKUP_TIMEOUT_S)

    def _answer_watch(
        self, request_id: Any, args: dict[str, Any]
    ) -> tuple[dict[str, Any], float | None]:
        unknown = sorted(set(args) - {"hz"})
        if unknown:
            message = f"watch: unknown argument {unknown[0]!r}; it takes only hz"
            return self._error(request_id, ErrorCode.BAD_ARGS, message), None
        hz = args.get("hz")
        if hz is None:
            return {"id": request_id, "ok": True, "result": {"watching": True, "hz": None}}, 0.0
        if isinstance(hz, bool) or not isinstance(hz, int | float) or not 0 < hz < math.inf:
            message = f"watch: hz must be a number > 0, got {json.dumps(hz)}"
            return self._error(request_id, ErrorCode.BAD_ARGS, message), None
        return {"id": request_id, "ok": True, "result": {"watching": True, "hz": hz}}, 1.0 / hz

    def _error(self, request_id: Any, code: ErrorCode, message: str) -> dict[str, Any]:
        self._errors[code] += 1
        return error_reply(request_id, code, message)

    def _internal(self, request_id: Any, cmd: str, exc: Exception) -> dict[str, Any]:
        detail = str(exc).splitlines()[0] if str(exc) else ""
        what = f"{type(exc).__name__}: {detail}" if detail else type(exc).__name__
        message = f"internal error in {cmd!r} ({what}); the daemon's log has the details"
        return self._error(request_id, ErrorCode.INTERNAL, message)

    def _encode_reply(self, reply: dict[str, Any]) -> bytes:
        try:
            data = encode_line(reply)
        except (TypeError, ValueError) as exc:
            log.error("a command's result is not JSON-able", cmd_id=reply.get("id"), error=str(exc))
            message = f"internal error: the result is not JSON-able ({exc})"
            return encode_line(self._error(reply.get("id"), ErrorCode.INTERNAL, message))
        if len(data) > MAX_LINE_BYTES + 1:
            log.error("a command's result is too long", bytes=len(data), limit=MAX_LINE_BYTES)
            message = f"internal error: the result is {len(data)} bytes, over the line limit"
            return encode_line(self._error(reply.get("id"), ErrorCode.INTERNAL, message))
        return data

    # ---- telemetry -----------------------------------------------------------------------

    def _start_watching(self, client: _Client, interval_s: float) -> None:
        client.interval_s = interval_s
        client.next_due_s = 0.0
        if client.queue is not None:
            return  # already watching: only the rate changes
        client.queue = asyncio.Queue(maxsize=self.watch_queue_lines)
        client.sender = asyncio.create_task(
            self._stream(client), name=f"wormd-watch-{client.number}"
        )
        self._watchers[client] = None
        log.debug("client is watching", client=client.number, interval_s=interval_s)

    def _stop_watching(self, client: _Client) -> None:
        self._watchers.pop(client, None)
        if client.sender is not None and client.sender is not asyncio.current_task():
            client.sender.cancel()

    async def _stream(self, client: _Client) -> None:
        """Write a watcher's queued events; whatever has piled up goes in one write."""
        assert client.queue is not None
        queue = client.queue
        writer = client.writer
        try:
            while True:
                lines = [await queue.get()]
                while not queue.empty():
                    lines.append(queue.get_nowait())
                if writer.is_closing():
                    return
                writer.writelines(lines)
                await asyncio.wait_for(writer.drain(), self.write_timeout_s)
        except TimeoutError:
            self._drop_watcher(client, f"it read nothing for {self.write_timeout_s:g} s")
        except ConnectionError:
            pass  # the connection's own task cleans up

    def _drop_watcher(self, client: _Client, why: str) -> None:
        if client not in self._watchers:
            return
        self._dropped_watchers += 1
        log.warning("dropped a slow watcher", client=client.number, reason=why)
        self._stop_watching(client)
        # abort, not close: close would wait for a buffer this client never reads.
        client.writer.transport.abort()

    def publish(self, event: Mapping[str, Any]) -> None:
        """Send an event (telemetry) to every watcher. Never waits, never raises for a client.

        The event is encoded once; an ``"event": "telemetry"`` field is added if it has no
        ``event``. A watcher whose queue is full is disconnected (counted and logged).
        """
        if not self._watchers:
            return
        if "event" not in event:
            event = {"event": "telemetry", **event}
        try:
            data = encode_line(event)
        except (TypeError, ValueError) as exc:
            self._unencodable_events += 1
            log.error("dropped a telemetry event that is not JSON-able", error=str(exc))
            return
        if len(data) > MAX_LINE_BYTES + 1:
            self._unencodable_events += 1
            log.error("dropped a telemetry event over the line limit", bytes=len(data))
            return
        self._published += 1
        now_s = time.monotonic()
        for client in list(self._watchers):
            if client.interval_s:
                if now_s < client.next_due_s:
                    continue
                late_s = now_s - client.next_due_s
                client.next_due_s = (
                    client.next_due_s + client.interval_s
                    if late_s < client.interval_s
                    else now_s + client.interval_s
                )
            assert client.queue is not None
            try:
                client.queue.put_nowait(data)
            except asyncio.QueueFull:
                self._drop_watcher(client, f"its queue of {self.watch_queue_lines} lines is full")

    def stats(self) -> dict[str, Any]:
        """Counters for the daemon's status and logs."""
        return {
            "clients": len(self._clients),
            "watchers": len(self._watchers),
            "dropped_watchers": self._dropped_watchers,
            "connections": self._connections,
            "requests": self._requests,
            "errors": dict(sorted(self._errors.items())),
            "oversized_lines": self._oversized_lines,
            "write_timeouts": self._write_timeouts,
            "idle_timeouts": self._idle_timeouts,
            "published_events": self._published,
            "unencodable_events": self._unencodable_events,
            "refused_by_role": self._refused_by_role,
        }
