"""Tell systemd how the daemon is doing (sd_notify), in plain Python and without ever failing.

systemd's notification protocol is one datagram per message to the AF_UNIX socket named by
``$NOTIFY_SOCKET`` (a leading ``@`` means the Linux abstract namespace), the message being
newline-separated ``KEY=value`` assignments: ``READY=1``, ``STATUS=...``, ``WATCHDOG=1``,
``STOPPING=1``. See sd_notify(3) and systemd's ``notify-selfcontained-example.py``.

A :class:`Notifier` is a no-op when the daemon does not run under systemd (no ``$NOTIFY_SOCKET``),
and never raises into the caller because of the socket: the socket is non-blocking (a full
receive queue drops the message rather than stalling the control loop), and a failed send is
logged once per outage rather than once per watchdog ping.

The watchdog applies to this process only if ``$WATCHDOG_USEC`` is set and ``$WATCHDOG_PID`` is
unset or names this process (a child that inherited the environment must not think it is
watched); :attr:`Notifier.watchdog_interval_s` is then the ping interval, else None: a quarter of
the timeout (sd_watchdog_enabled(3) asks for half at most), so that a ping after a late cycle still
comes well inside half the timeout and a lost datagram costs no restart.
"""

from __future__ import annotations

import os
import re
import socket
from collections.abc import Mapping
from types import TracebackType
from typing import Final, Self

import structlog

log = structlog.get_logger(__name__)

#: systemd reads at most this many bytes of one notification (NOTIFY_BUFFER_MAX); a STATUS text
#: is cut well below it so that it never takes the other fields of its message with it.
STATUS_MAX_CHARS: Final = 1024
#: Pings per watchdog timeout (WATCHDOG_USEC): the loop pings every timeout / this.
WATCHDOG_PINGS_PER_TIMEOUT: Final = 4

_FIELD_NAME = re.compile(r"[A-Z][A-Z0-9_]*\Z")
# Control characters would end the assignment (a newline starts another one) or garble the
# status line in `systemctl status`.
_CONTROL_CHARS = re.compile(r"[\x00-\x1f\x7f]+")


def sanitise_value(text: str) -> str:
    """``text`` as one safe line: runs of control characters (newlines too) become one space."""
    return _CONTROL_CHARS.sub(" ", text).strip()


def _socket_address(notify_socket: str) -> str | None:
    """The address to send to, for a ``$NOTIFY_SOCKET`` value; None if it is not usable."""
    if notify_socket.startswith("@") and len(notify_socket) > 1:
        return "\0" + notify_socket[1:]
    if notify_socket.startswith("/"):
        return notify_socket
    return None


def _parse_watchdog_usec(environ: Mapping[str, str]) -> int | None:
    """The watchdog timeout in microseconds if it applies to this process, else None."""
    usec_text = environ.get("WATCHDOG_USEC")
    if not usec_text:
        return None
    pid_text = environ.get("WATCHDOG_PID")
    if pid_text:
        try:
            pid = int(pid_text)
        except ValueError:
            log.warning(
                "sd_watchdog_ignored", reason="WATCHDOG_PID is not a number", value=pid_text
            )
            return None
        if pid != os.getpid():
            return None  # the watchdog belongs to another process (our parent, usually)
    try:
        usec = int(usec_text)
    except ValueError:
        usec = 0
    if usec <= 0:
        log.warning(
            "sd_watchdog_ignored", reason="WATCHDOG_USEC is not a positive integer", value=usec_text
        )
        return None
    return usec


class Notifier:
    """Sends sd_notify messages to systemd; every method is a cheap no-op outside systemd."""

    def __init__(self, notify_socket: str | None = None, watchdog_usec: int | None = None) -> None:
        """``notify_socket`` as ``$NOTIFY_SOCKET`` spells it (a path or ``@name``), or None."""
        self._address: str | None = None
        if notify_socket:
            self._address = _socket_address(notify_socket)
            if self._address is None:
                log.warning(
                    "sd_notify_disabled",
                    reason="NOTIFY_SOCKET is neither an absolute path nor @abstract",
                    notify_socket=notify_socket,
                )
        if watchdog_usec is not None and watchdog_usec <= 0:
            raise ValueError(f"watchdog_usec must be positive, got {watchdog_usec}")
        self._watchdog_usec = watchdog_usec
        self._socket: socket.socket | None = None
        self._closed = False
        self._failing = False  # set after a failed send is logged; cleared by a successful one
        self.failed_sends = 0

    @classmethod
    def from_environment(
        cls, environ: Mapping[str, str] | None = None, *, unset_environment: bool = False
    ) -> Self:
        """A notifier for ``$NOTIFY_SOCKET``, ``$WATCHDOG_USEC`` and ``$WATCHDOG_PID``.

        With ``unset_environment``, those variables are removed from ``os.environ`` afterwards,
        so that child processes (the relearning worker) do not inherit them.
        """
        env = os.environ if environ is None else environ
        notifier = cls(env.get("NOTIFY_SOCKET") or None, _parse_watchdog_usec(env))
        if unset_environment:
            for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(name, None)
        return notifier

    @property
    def enabled(self) -> bool:
        """True when there is a notification socket to send to (the daemon runs under systemd)."""
        return self._address is not None and not self._closed

    @property
    def watchdog_usec(self) -> int | None:
        """systemd's watchdog timeout for this process in microseconds, or None."""
        return self._watchdog_usec

    @property
    def watchdog_interval_s(self) -> float | None:
        """How often to call :meth:`watchdog` (a quarter of the timeout), or None when not
        watched."""
        if self._watchdog_usec is None:
            return None
        return self._watchdog_usec / WATCHDOG_PINGS_PER_TIMEOUT / 1_000_000

    def ready(self, status: str | None = None) -> bool:
        """Startup is finished (the bus is up): ``READY=1``, with a status line if given."""
        if status is None:
            return self.send("READY=1")
        return self.notify(READY="1", STATUS=status)

    def status(self, text: str) -> bool:
        """One line for ``systemctl status``; newlines and control characters become spaces."""
        return self.notify(STATUS=text)

    def watchdog(self) -> bool:
        """Keep-alive ping: call it only from a healthy control loop."""
        return self.send("WATCHDOG=1")

    def stopping(self) -> bool:
        """Shutdown has begun (SIGTERM received; the safe stop is under way)."""
        return self.send("STOPPING=1")

    def extend_timeout(self, seconds: float) -> bool:
        """Ask for ``seconds`` more before systemd gives up on a start or a stop in progress."""
        return self.notify(EXTEND_TIMEOUT_USEC=str(max(1, round(seconds * 1_000_000))))

    def notify(self, **fields: str) -> bool:
        """Send ``KEY=value`` fields in one message; values are made single-line.

        Raises ValueError for a field name systemd could not parse (a programming error);
        never raises because of the socket.
        """
        if not fields:
            raise ValueError("notify() needs at least one field, e.g. READY='1'")
        lines = []
        for name, value in fields.items():
            if not _FIELD_NAME.match(name):
                raise ValueError(f"sd_notify field name must be upper case A-Z0-9_, got {name!r}")
            text = sanitise_value(str(value))
            if name == "STATUS" and len(text) > STATUS_MAX_CHARS:
                text = text[: STATUS_MAX_CHARS - 3] + "..."
            lines.append(f"{name}={text}")
        return self.send("\n".join(lines))

    def send(self, message: str) -> bool:
        """Send ``message`` as it is; True if systemd's socket took it, False otherwise."""
        if self._address is None or self._closed:
            return False
        try:
            if self._socket is None:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                sock.setblocking(False)
                self._socket = sock
            # sendto (not connect) each time: systemd re-creates its socket on daemon-reexec.
            self._socket.sendto(message.encode("utf-8", "replace"), self._address)
        except OSError as exc:
            self.failed_sends += 1
            if not self._failing:
                self._failing = True
                log.warning(
                    "sd_notify_failed",
                    message=message.split("\n", 1)[0],
                    notify_socket=self._display_address(),
                    error=f"{type(exc).__name__}: {exc}",
                    hint="logged once; further failures are counted in failed_sends",
                )
            return False
        if self._failing:
            self._failing = False
            log.info("sd_notify_recovered", failed_sends=self.failed_sends)
        return True

    def close(self) -> None:
        """Release the socket; later calls are no-ops. Idempotent."""
        self._closed = True
        if self._socket is not None:
            self._socket.close()
            self._socket = None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"Notifier(notify_socket={self._display_address()!r}, "
            f"watchdog_interval_s={self.watchdog_interval_s!r})"
        )

    def _display_address(self) -> str | None:
        if self._address is None:
            return None
        return "@" + self._address[1:] if self._address.startswith("\0") else self._address
