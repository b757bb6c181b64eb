"""sd_notify against real AF_UNIX datagram sockets: a path in tmp_path and an abstract name."""

from __future__ import annotations

import os
import socket
import uuid

import pytest
import structlog

from controller.daemon.sdnotify import STATUS_MAX_CHARS, Notifier, sanitise_value


@pytest.fixture
def path_socket(tmp_path):
    """A bound datagram socket standing in for systemd's; yields (NOTIFY_SOCKET value, socket)."""
    path = tmp_path / "notify"
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind(str(path))
    receiver.settimeout(1.0)
    yield str(path), receiver
    receiver.close()


@pytest.fixture
def abstract_socket():
    name = f"wormd-test-{uuid.uuid4().hex}"
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind("\0" + name)
    receiver.settimeout(1.0)
    yield "@" + name, receiver
    receiver.close()


def notifier_for(notify_socket: str, **extra: str) -> Notifier:
    return Notifier.from_environment({"NOTIFY_SOCKET": notify_socket, **extra})


@pytest.mark.parametrize("receiver_fixture", ["path_socket", "abstract_socket"])
def test_messages_are_exact_bytes(request, receiver_fixture):
    address, receiver = request.getfixturevalue(receiver_fixture)
    with notifier_for(address) as notifier:
        assert notifier.enabled
        assert notifier.ready()
        assert receiver.recv(4096) == b"READY=1"
        assert notifier.watchdog()
        assert receiver.recv(4096) == b"WATCHDOG=1"
        assert notifier.status("walking: gait two-motion, 6/6 segments")
        assert receiver.recv(4096) == b"STATUS=walking: gait two-motion, 6/6 segments"
        assert notifier.stopping()
        assert receiver.recv(4096) == b"STOPPING=1"
        assert notifier.send("RELOADING=1")
        assert receiver.recv(4096) == b"RELOADING=1"


def test_status_is_one_line(path_socket):
    address, receiver = path_socket
    with notifier_for(address) as notifier:
        notifier.status("segment 3 failed\nrelearning\r\n\x00now\tplease")
        assert receiver.recv(4096) == b"STATUS=segment 3 failed relearning now please"
        notifier.status("x" * (STATUS_MAX_CHARS * 3))
        received = receiver.recv(65536)
        assert received.startswith(b"STATUS=xxx")
        assert len(received) == len("STATUS=") + STATUS_MAX_CHARS
        assert received.endswith(b"...")


def test_ready_with_status_and_notify_fields(path_socket):
    address, receiver = path_socket
    with notifier_for(address) as notifier:
        notifier.ready(status="bus up:\n24 servos")
        assert receiver.recv(4096) == b"READY=1\nSTATUS=bus up: 24 servos"
        notifier.notify(ERRNO="5", STATUS="bus lost")
        assert receiver.recv(4096) == b"ERRNO=5\nSTATUS=bus lost"
        notifier.extend_timeout(2.5)
        assert receiver.recv(4096) == b"EXTEND_TIMEOUT_USEC=2500000"


def test_bad_field_name_is_a_programming_error(path_socket):
    address, _ = path_socket
    with notifier_for(address) as notifier:
        with pytest.raises(ValueError, match="upper case"):
            notifier.notify(ready="1")
        with pytest.raises(ValueError, match="at least one field"):
            notifier.notify()


def test_watchdog_interval_is_half_the_timeout(path_socket):
    address, _ = path_socket
    notifier = notifier_for(address, WATCHDOG_USEC="5000000", WATCHDOG_PID=str(os.getpid()))
    assert notifier.watchdog_usec == 5_000_000
    assert notifier.watchdog_interval_s == pytest.approx(1.25)
    # WATCHDOG_PID unset: the watchdog applies to whoever reads it.
    assert notifier_for(address, WATCHDOG_USEC="3000000").watchdog_interval_s == pytest.approx(0.75)
    # No watchdog configured.
    assert notifier_for(address).watchdog_interval_s is None


def test_watchdog_of_another_process_does_not_apply(path_socket):
    address, _ = path_socket
    other_pid = os.getppid() if os.getppid() != os.getpid() else os.getpid() + 1
    notifier = notifier_for(address, WATCHDOG_USEC="5000000", WATCHDOG_PID=str(other_pid))
    assert notifier.watchdog_interval_s is None
    assert notifier.watchdog_usec is None
    assert notifier.enabled  # the notification socket itself still applies


@pytest.mark.parametrize("usec", ["", "0", "-5", "soon"])
def test_unusable_watchdog_usec_means_no_watchdog(usec):
    assert Notifier.from_environment({"WATCHDOG_USEC": usec}).watchdog_interval_s is None


def test_without_notify_socket_everything_is_a_silent_no_op():
    with structlog.testing.capture_logs() as logs:
        notifier = Notifier.from_environment({})
        assert not notifier.enabled
        assert not notifier.ready()
        assert not notifier.status("idle")
        assert not notifier.watchdog()
        assert not notifier.stopping()
        notifier.close()
        notifier.close()
    assert logs == []
    assert notifier.failed_sends == 0


def test_unreachable_socket_does_not_raise_and_logs_once(tmp_path):
    notifier = notifier_for(str(tmp_path / "nobody-listens-here"))
    assert notifier.enabled
    with structlog.testing.capture_logs() as logs:
        for _ in range(5):
            assert not notifier.watchdog()
        assert not notifier.status("still here")
    assert notifier.failed_sends == 6
    failures = [entry for entry in logs if entry["event"] == "sd_notify_failed"]
    assert len(failures) == 1
    assert failures[0]["log_level"] == "warning"
    notifier.close()


def test_failure_is_logged_again_after_a_recovery(tmp_path):
    path = tmp_path / "notify"
    notifier = notifier_for(str(path))
    with structlog.testing.capture_logs() as logs:
        assert not notifier.ready()
        receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        receiver.bind(str(path))
        try:
            assert notifier.ready()
            assert receiver.recv(4096) == b"READY=1"
        finally:
            receiver.close()
        path.unlink()
        assert not notifier.watchdog()
    events = [entry["event"] for entry in logs]
    assert events == ["sd_notify_failed", "sd_notify_recovered", "sd_notify_failed"]
    notifier.close()


def test_full_receive_queue_does_not_block(path_socket):
    address, receiver = path_socket
    with notifier_for(address) as notifier, structlog.testing.capture_logs() as logs:
        sent = [notifier.status("y" * 900) for _ in range(2000)]  # nobody reads meanwhile
    assert [entry["event"] for entry in logs] == ["sd_notify_failed"]
    assert all(sent[:5])
    assert not all(sent), "the receive queue never filled; the test proves nothing"
    assert receiver.recv(4096).startswith(b"STATUS=y")


def test_relative_notify_socket_is_disabled_with_a_warning():
    with structlog.testing.capture_logs() as logs:
        notifier = Notifier.from_environment({"NOTIFY_SOCKET": "relative/path"})
    assert not notifier.enabled
    assert [entry["event"] for entry in logs] == ["sd_notify_disabled"]


def test_closed_notifier_sends_nothing(path_socket):
    address, receiver = path_socket
    notifier = notifier_for(address)
    notifier.close()
    assert not notifier.enabled
    assert not notifier.ready()
    receiver.settimeout(0.05)
    with pytest.raises(TimeoutError):
        receiver.recv(4096)


def test_unset_environment(monkeypatch, path_socket):
    address, _ = path_socket
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    monkeypatch.setenv("WATCHDOG_USEC", "5000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    notifier = Notifier.from_environment(unset_environment=True)
    assert notifier.enabled
    assert notifier.watchdog_interval_s == pytest.approx(1.25)
    assert "NOTIFY_SOCKET" not in os.environ
    assert "WATCHDOG_USEC" not in os.environ
    assert "WATCHDOG_PID" not in os.environ
    notifier.close()


def test_sanitise_value():
    assert sanitise_value("  a\n\nb\r\nc  ") == "a b c"
    assert sanitise_value("plain") == "plain"
