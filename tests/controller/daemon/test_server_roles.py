"""Roles on the control socket: who may send what, from the peer's uid and gid and the groups.

The group and user databases are fakes (:class:`Directory`) and the peer's credentials are
injected into the server (``peer_of``), so no test needs real groups, users or root; the tests
run the same as root (whose uid 0 is always an operator) and as anyone else.
"""

from __future__ import annotations

import asyncio
import contextlib
import grp
import os
import pwd
import shutil
import tempfile
import threading
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog.testing

from controller.daemon import server as server_module
from controller.daemon.commands import COMMANDS
from controller.daemon.config import SocketConfig, config_from_mapping
from controller.daemon.server import (
    OBSERVER_COMMANDS,
    ROLE_REFUSAL_CODE,
    WATCH,
    ControlServer,
    PeerCredentials,
    Role,
    Roles,
)
from tests.controller.daemon.test_server import Client
from wormcore.errors import ConfigError

DAEMON_UID = 990
OPERATORS_GID = 900
OBSERVERS_GID = 901
USERS_GID = 100
#: Every command the daemon serves, and the one the server answers itself.
EVERY_COMMAND = (*COMMANDS, WATCH)
OPERATOR_ONLY = tuple(cmd for cmd in EVERY_COMMAND if cmd not in OBSERVER_COMMANDS)


class Directory:
    """A fake group and user database, in the shape of ``grp.getgrnam`` and ``pwd.getpwuid``;
    it counts its lookups and can be made to hang (``gate``) like a stuck name service."""

    def __init__(self) -> None:
        self.groups = {
            "ops": grp.struct_group(("ops", "x", OPERATORS_GID, ["alice", "both"])),
            "obs": grp.struct_group(("obs", "x", OBSERVERS_GID, ["olga", "both"])),
            "users": grp.struct_group(("users", "x", USERS_GID, [])),
        }
        self.users = {
            uid: pwd.struct_passwd((name, "x", uid, gid, "", f"/home/{name}", "/bin/sh"))
            for name, uid, gid in [
                ("alice", 1001, USERS_GID),  # operator by the group's member list
                ("olga", 1002, USERS_GID),  # observer by the member list
                ("eve", 1003, USERS_GID),  # in neither group
                ("carl", 1004, OPERATORS_GID),  # operator by the primary group in passwd
                ("bob", 1005, OBSERVERS_GID),  # observer by the primary group in passwd
                ("both", 1006, USERS_GID),  # in both lists: the operator role wins
            ]
        }
        self.group_lookups = 0
        self.user_lookups = 0
        self.gate: threading.Event | None = None

    def getgrnam(self, name: str) -> grp.struct_group:
        self.group_lookups += 1  # counted as it starts, hanging or not
        if self.gate is not None:
            assert self.gate.wait(10.0), "the test never released the lookup"
        return self.groups[name]

    def getpwuid(self, uid: int) -> pwd.struct_passwd:
        self.user_lookups += 1
        return self.users[uid]

    def roles(
        self, operator_group: str | None = "ops", observer_group: str | None = "obs"
    ) -> Roles:
        return Roles(
            operator_group=operator_group,
            observer_group=observer_group,
            daemon_uid=DAEMON_UID,
            getgrnam=self.getgrnam,
            getpwuid=self.getpwuid,
        )


def peer(uid: int, gid: int = USERS_GID) -> PeerCredentials:
    return PeerCredentials(pid=4242, uid=uid, gid=gid)


@pytest.fixture
def directory() -> Directory:
    return Directory()


# ---- the role as a pure function -----------------------------------------------------------


@pytest.mark.parametrize(
    ("uid", "gid", "role"),
    [
        (0, 0, Role.OPERATOR),  # root
        (DAEMON_UID, DAEMON_UID, Role.OPERATOR),  # the daemon's own user
        (1001, USERS_GID, Role.OPERATOR),  # alice: in the operator group's member list
        (1004, OPERATORS_GID, Role.OPERATOR),  # carl: the operator group is his primary one
        (1004, USERS_GID, Role.OPERATOR),  # ... even connecting under another gid (newgrp)
        (1003, OPERATORS_GID, Role.OPERATOR),  # eve connecting with the operators' gid (sg)
        (1006, USERS_GID, Role.OPERATOR),  # both: in both groups, the operator role wins
        (1002, USERS_GID, Role.OBSERVER),  # olga: in the observer group's member list
        (1005, OBSERVERS_GID, Role.OBSERVER),  # bob: the observer group is his primary one
        (1003, OBSERVERS_GID, Role.OBSERVER),  # eve connecting with the observers' gid
        (1003, USERS_GID, Role.OUTSIDER),  # eve: in neither
        (5000, USERS_GID, Role.OUTSIDER),  # no passwd entry: only the gid counts
        (5000, OBSERVERS_GID, Role.OBSERVER),
        (5000, OPERATORS_GID, Role.OPERATOR),
    ],
)
def test_the_role_from_uid_gid_and_groups(
    directory: Directory, uid: int, gid: int, role: Role
) -> None:
    assert directory.roles().role_of(peer(uid, gid)) is role


def test_without_an_observer_group_a_non_operator_is_an_outsider(directory: Directory) -> None:
    roles = directory.roles(observer_group=None)
    assert roles.role_of(peer(1002)) is Role.OUTSIDER  # olga is nobody's observer now
    assert roles.role_of(peer(1001)) is Role.OPERATOR


def test_no_operator_group_makes_everyone_an_operator_without_looking_anything_up() -> None:
    def no_lookup(_key: Any) -> Any:
        raise AssertionError("looked up a group or user")

    roles = Roles(getgrnam=no_lookup, getpwuid=no_lookup)
    assert Roles() == Roles(daemon_uid=os.getuid())  # the default is today's behaviour
    for who in (peer(0), peer(1003), peer(5000, 5000), None):
        assert not roles.needs_lookup(who)
        assert roles.role_of(who) is Role.OPERATOR
    assert roles.allowed(Role.OPERATOR) is None  # everything


def test_root_and_the_daemons_user_need_no_lookup_and_unknown_peers_are_outsiders(
    directory: Directory,
) -> None:
    roles = directory.roles()
    assert not roles.needs_lookup(peer(0)) and not roles.needs_lookup(peer(DAEMON_UID))
    assert not roles.needs_lookup(None)
    assert roles.role_of(None) is Role.OUTSIDER  # no credentials: not trusted
    assert directory.group_lookups == directory.user_lookups == 0
    assert roles.needs_lookup(peer(1003))


def test_a_group_that_disappeared_has_no_members(directory: Directory) -> None:
    roles = directory.roles()
    del directory.groups["ops"]
    assert roles.role_of(peer(1001)) is Role.OUTSIDER
    assert roles.role_of(peer(1002)) is Role.OBSERVER
    assert roles.role_of(peer(0)) is Role.OPERATOR


def test_what_each_role_may_send(directory: Directory) -> None:
    roles = directory.roles()
    assert roles.allowed(Role.OPERATOR) is None
    assert roles.allowed(Role.OBSERVER) == frozenset(
        {"status", "watch", "gaits", "estop", "profile"}
    )
    assert roles.allowed(Role.OUTSIDER) == frozenset({"estop"})


def test_the_refusals_name_the_role_the_command_and_the_group_to_join(
    directory: Directory,
) -> None:
    roles = directory.roles()
    assert roles.refusal("walk", Role.OBSERVER, peer(1002)) == (
        "uid 1002 is an observer (group 'obs'): 'walk' needs the operator group 'ops'; "
        "estop, status, watch, gaits, profile are allowed"
    )
    assert roles.refusal("walk", Role.OUTSIDER, peer(1003)) == (
        "uid 1003 is in neither the operator group 'ops' nor the observer group 'obs': 'walk' "
        "needs the operator group; only estop is allowed"
    )
    assert "'status' needs one of them" in roles.refusal("status", Role.OUTSIDER, peer(1003))
    alone = directory.roles(observer_group=None)
    assert alone.refusal("status", Role.OUTSIDER, peer(1003)) == (
        "uid 1003 is not in the operator group 'ops': 'status' needs it; only estop is allowed"
    )
    assert "no peer credentials" in roles.refusal("walk", Role.OUTSIDER, None)
    assert "could not be looked up (slow)" in roles.refusal("walk", None, peer(1003), "slow")


def test_an_observer_group_needs_an_operator_group_and_differs_from_it() -> None:
    with pytest.raises(ValueError, match="needs an operator group"):
        Roles(observer_group="obs")
    with pytest.raises(ValueError, match="both operator and observer"):
        Roles(operator_group="ops", observer_group="ops")


# ---- the config keys ------------------------------------------------------------------------


def existing_group() -> str:
    """A group this machine has whoever runs the tests: the primary one of the process."""
    return grp.getgrgid(os.getgid()).gr_name


def missing_group() -> str:
    name = "wormd-test-no-such-group"
    with pytest.raises(KeyError):
        grp.getgrnam(name)
    return name


def test_the_defaults_keep_a_single_group_that_may_do_everything() -> None:
    config = SocketConfig()
    assert config.operator_group is None and config.observer_group is None
    assert config_from_mapping({"socket": {"mode": "0660"}}).socket == SocketConfig(mode=0o660)


def test_existing_groups_are_accepted() -> None:
    name = existing_group()
    socket = config_from_mapping({"socket": {"operator_group": name}}).socket
    assert socket.operator_group == name and socket.observer_group is None


@pytest.mark.parametrize("key", ["operator_group", "observer_group"])
def test_a_group_that_does_not_exist_is_a_config_error_naming_the_key(key: str) -> None:
    name = missing_group()
    section = {"operator_group": existing_group(), key: name}
    with pytest.raises(ConfigError) as excinfo:
        config_from_mapping({"socket": section}, source="wormd.yaml")
    message = str(excinfo.value)
    assert "\n" not in message
    assert f"config key socket.{key}:" in message
    assert f"there is no group '{name}' on this machine" in message
    assert message.startswith("wormd.yaml:")


def test_an_observer_group_alone_or_equal_to_the_operator_group_is_a_config_error() -> None:
    name = existing_group()
    with pytest.raises(ConfigError, match=r"socket\.observer_group: .* has no effect without"):
        config_from_mapping({"socket": {"observer_group": name}})
    with pytest.raises(ConfigError, match=r"socket\.observer_group: .* not both"):
        config_from_mapping({"socket": {"operator_group": name, "observer_group": name}})
    with pytest.raises(ConfigError, match=r"socket\.operator_group: expected the name of"):
        config_from_mapping({"socket": {"operator_group": ""}})


# ---- end to end, through a real socket with faked peer credentials -----------------------


@pytest.fixture
def sock_path() -> Iterator[Path]:
    directory = tempfile.mkdtemp(prefix="wormd-", dir="/tmp")
    yield Path(directory) / "w.sock"
    shutil.rmtree(directory, ignore_errors=True)


class Daemon:
    """A server with a handler that records what reached it."""

    def __init__(self) -> None:
        self.calls: list[str] = []

    async def handle(self, cmd: str, args: dict[str, Any]) -> Any:
        self.calls.append(cmd)
        return {"done": cmd}


@contextlib.asynccontextmanager
async def serving(
    path: Path, daemon: Daemon, who: PeerCredentials | None, **kwargs: Any
) -> AsyncIterator[ControlServer]:
    server = ControlServer(
        path, daemon.handle, COMMANDS, {"sim": True}, peer_of=lambda _writer: who, **kwargs
    )
    await server.start()
    try:
        yield server
    finally:
        await server.close()


async def send_each(path: Path, commands: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """Each command on one connection; the reply to each."""
    client = await Client.connect(path)
    try:
        return {cmd: await client.call({"id": cmd, "cmd": cmd}) for cmd in commands}
    finally:
        await client.close()


def run(coro: Any) -> Any:
    return asyncio.run(coro)


def test_an_observer_may_look_and_estop_but_nothing_else(
    sock_path: Path, directory: Directory
) -> None:
    daemon = Daemon()

    async def scenario() -> dict[str, dict[str, Any]]:
        async with serving(sock_path, daemon, peer(1002), roles=directory.roles()) as server:
            replies = await send_each(sock_path, EVERY_COMMAND)
            assert server.stats()["refused_by_role"] == len(OPERATOR_ONLY)
            return replies

    with structlog.testing.capture_logs() as logs:
        replies = run(scenario())
    for cmd in OBSERVER_COMMANDS:
        assert replies[cmd]["ok"] is True, replies[cmd]
    assert replies["watch"]["result"] == {"watching": True, "hz": None}
    assert set(OPERATOR_ONLY) >= {"walk", "relax", "learn", "arm", "health", "stop", "fault"}
    for cmd in OPERATOR_ONLY:
        assert replies[cmd]["ok"] is False, replies[cmd]
        assert replies[cmd]["error"]["code"] == ROLE_REFUSAL_CODE
        assert replies[cmd]["error"]["message"] == (
            f"uid 1002 is an observer (group 'obs'): {cmd!r} needs the operator group 'ops'; "
            f"estop, status, watch, gaits, profile are allowed"
        )
    assert daemon.calls == ["status", "estop", "gaits", "profile"]  # the refused never reach it
    refusals = [
        entry for entry in logs if entry["event"] == "command refused for the client's role"
    ]
    assert [entry["cmd"] for entry in refusals] == list(OPERATOR_ONLY)
    for entry in refusals:
        assert entry["log_level"] == "info"
        assert (entry["peer_uid"], entry["peer_pid"], entry["role"]) == (1002, 4242, "observer")
    # The role is looked up once for the connection, not per command.
    assert directory.user_lookups == 1


@pytest.mark.parametrize("who", [peer(1001), peer(1004, OPERATORS_GID), peer(0), peer(DAEMON_UID)])
def test_an_operator_may_send_everything(
    sock_path: Path, directory: Directory, who: PeerCredentials
) -> None:
    daemon = Daemon()

    async def scenario() -> dict[str, dict[str, Any]]:
        async with serving(sock_path, daemon, who, roles=directory.roles()):
            return await send_each(sock_path, EVERY_COMMAND)

    replies = run(scenario())
    assert all(reply["ok"] for reply in replies.values()), replies
    assert daemon.calls == list(COMMANDS)


@pytest.mark.parametrize("who", [peer(1003), peer(5000, 5000), None])
def test_without_roles_configured_everyone_who_connects_may_send_everything(
    sock_path: Path, who: PeerCredentials | None
) -> None:
    daemon = Daemon()

    async def scenario() -> dict[str, dict[str, Any]]:
        async with serving(sock_path, daemon, who):  # no roles: today's behaviour
            return await send_each(sock_path, EVERY_COMMAND)

    replies = run(scenario())
    assert all(reply["ok"] for reply in replies.values()), replies
    assert daemon.calls == list(COMMANDS)


@pytest.mark.parametrize(
    ("who", "observer_group"),
    [(peer(1003), "obs"), (peer(1002), None), (None, "obs")],
    ids=["in-neither-group", "observer-group-unset", "no-credentials"],
)
def test_a_non_member_may_send_only_estop(
    sock_path: Path, directory: Directory, who: PeerCredentials | None, observer_group: str | None
) -> None:
    daemon = Daemon()
    roles = directory.roles(observer_group=observer_group)

    async def scenario() -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
        async with serving(sock_path, daemon, who, roles=roles):
            client = await Client.connect(sock_path)
            hello = client.hello
            await client.close()
            return hello, await send_each(sock_path, EVERY_COMMAND)

    hello, replies = run(scenario())
    assert hello["event"] == "hello"  # everyone who connects gets the hello line
    assert replies["estop"] == {"id": "estop", "ok": True, "result": {"done": "estop"}}
    for cmd in EVERY_COMMAND:
        if cmd != "estop":
            assert replies[cmd]["error"]["code"] == ROLE_REFUSAL_CODE, replies[cmd]
            assert "only estop is allowed" in replies[cmd]["error"]["message"]
    assert daemon.calls == ["estop"]


def test_estop_never_waits_for_a_stuck_group_lookup(
    sock_path: Path, directory: Directory, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(server_module, "ROLE_LOOKUP_TIMEOUT_S", 0.2)
    gate = directory.gate = threading.Event()  # the name service hangs until released
    daemon = Daemon()

    async def scenario() -> None:
        async with serving(sock_path, daemon, peer(1001), roles=directory.roles()):
            client = await Client.connect(sock_path)
            try:
                estop = await asyncio.wait_for(client.call({"id": 1, "cmd": "estop"}), 1.0)
                assert estop["ok"] is True
                assert directory.group_lookups == 0  # the estop did not even try a lookup
                status = await client.call({"id": 2, "cmd": "status"})
                assert directory.group_lookups == 1  # that one is still hanging
                assert status["error"]["code"] == ROLE_REFUSAL_CODE
                assert (
                    "could not be looked up (no answer from the name service in 0.2 s)"
                    in (status["error"]["message"])
                )
                assert (await client.call({"id": 3, "cmd": "estop"}))["ok"] is True
                assert daemon.calls == ["estop", "estop"]
                gate.set()  # the name service answers again: the next command retries
                walk = await client.call({"id": 4, "cmd": "walk"})
                assert walk["ok"] is True, walk
                assert daemon.calls == ["estop", "estop", "walk"]
            finally:
                gate.set()
                await client.close()

    run(scenario())


def test_the_role_is_looked_up_again_for_a_new_connection(
    sock_path: Path, directory: Directory
) -> None:
    daemon = Daemon()

    async def scenario() -> None:
        async with serving(sock_path, daemon, peer(1003), roles=directory.roles()):
            before = await send_each(sock_path, ("walk", "status"))
            assert before["walk"]["ok"] is False and before["status"]["ok"] is False
            assert directory.user_lookups == 1  # once for the connection
            directory.groups["ops"].gr_mem.append("eve")  # eve is made an operator
            after = await send_each(sock_path, ("walk",))
            assert after["walk"]["ok"] is True
            assert directory.user_lookups == 2

    run(scenario())


def test_an_outsider_over_the_connection_limit_still_gets_its_estop_through(
    sock_path: Path, directory: Directory
) -> None:
    daemon = Daemon()

    async def scenario() -> None:
        async with serving(sock_path, daemon, peer(1003), roles=directory.roles(), max_clients=1):
            holder = await Client.connect(sock_path)
            late = await Client.connect(sock_path)
            assert (await late.call({"id": 1, "cmd": "estop"}))["ok"] is True
            assert daemon.calls == ["estop"]
            await late.close()
            await holder.close()

    run(scenario())
