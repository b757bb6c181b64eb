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


class BusError(WormdError):
    """A bus transaction could not be completed (after its retries)."""


class BusTimeoutError(BusError, TimeoutError):
    """A servo did not answer within the computed reply time, after every retry."""


class ConfigError(WormdError):
    """A configuration or scenario file that does not say what it must."""
