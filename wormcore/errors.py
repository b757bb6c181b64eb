"""The one exception tree of wormd: callers catch what they can act on.

Every message is written for the person who has to fix the problem: it says what was wrong,
with the offending value, and where that is useful, what to do about it.
"""

from __future__ import annotations


class WormdError(Exception):
    """Base of every error wormd raises on purpose."""


class ProtocolError(WormdError, ValueError):
    """Bytes that are not a valid Futaba packet, or a value that cannot be encoded in one."""


class ChecksumError(ProtocolError):
    """A packet whose XOR checksum does not match its contents."""


class PacketError(ProtocolError):
    """A packet with a bad header, impossible length fields or the wrong shape."""


class TransportError(WormdError):
    """The serial line itself failed: the port cannot be opened, read or written."""


class BusLostError(TransportError):
    """The bus has lost its line (the USB adapter unplugged, the tty answering EIO).

    The bus raises it for every failure of its transport, and for every call while the line is
    down, until :meth:`controller.bus.bus.Bus.reopen` succeeds; the runtime reacts by holding the
    robot, retrying the port and reporting it. A servo that does not answer is not this: that is
    a timeout in the transaction's result, judged by the health monitor.
    """


class BusError(WormdError):
    """A bus transaction could not be completed (after its retries)."""


class BusTimeoutError(BusError, TimeoutError):
    """A servo did not answer within the computed reply time, after every retry."""


class ConfigError(WormdError):
    """A configuration or scenario file that does not say what it must."""
