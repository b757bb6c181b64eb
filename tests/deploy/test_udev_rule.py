"""deploy/99-wormd-rs485.rules: well-formed udev rules naming the port wormd.service opens.

There is no udevadm on every test machine (and `udevadm verify` only exists from systemd 254),
so the syntax is checked here against udev(7): KEY[{attr}] OP "value", comma-separated, match
operators only on match keys, assignments only on assignable keys.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
RULES = REPO / "deploy" / "99-wormd-rs485.rules"
UNIT = REPO / "systemd" / "wormd.service"

# udev(7): keys that may be compared, and keys that may be assigned.
MATCH_KEYS = {
    "ACTION", "DEVPATH", "KERNEL", "KERNELS", "NAME", "SYMLINK", "SUBSYSTEM", "SUBSYSTEMS",
    "DRIVER", "DRIVERS", "ATTR", "ATTRS", "SYSCTL", "ENV", "CONST", "TAG", "TAGS", "TEST",
    "PROGRAM", "RESULT",
}  # fmt: skip
ASSIGN_KEYS = {
    "NAME", "SYMLINK", "OWNER", "GROUP", "MODE", "SECLABEL", "ATTR", "SYSCTL", "ENV", "TAG",
    "RUN", "LABEL", "GOTO", "IMPORT", "OPTIONS",
}  # fmt: skip
KEYS_WITH_ATTRIBUTE = {
    "ATTR",
    "ATTRS",
    "SYSCTL",
    "ENV",
    "CONST",
    "TEST",
    "SECLABEL",
    "RUN",
    "IMPORT",
}
MATCH_OPS = {"==", "!="}
ASSIGN_OPS = {"=", "+=", "-=", ":="}

TOKEN = re.compile(r'\s*([A-Z_]+)(?:\{([^}]+)\})?\s*(==|!=|\+=|-=|:=|=)\s*"((?:[^"\\]|\\.)*)"\s*')

Rule = list[tuple[str, str | None, str, str]]


def parse_rules(text: str) -> list[Rule]:
    rules = []
    for number, line in enumerate(text.replace("\\\n", "").splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        rule: Rule = []
        position = 0
        while position < len(line):
            token = TOKEN.match(line, position)
            assert token, f"line {number}: cannot parse at {line[position:]!r}"
            rule.append((token[1], token[2], token[3], token[4]))
            position = token.end()
            if position < len(line):
                assert line[position] == ",", f"line {number}: expected ',' at {line[position:]!r}"
                position += 1
        rules.append(rule)
    return rules


@pytest.fixture(scope="module")
def rules() -> list[Rule]:
    return parse_rules(RULES.read_text())


def fields(rule: Rule, op_set: set[str]) -> dict[str, str]:
    return {key + (f"{{{attr}}}" if attr else ""): value for key, attr, op, value in rule
            if op in op_set}  # fmt: skip


def test_file_name_orders_after_the_default_rules():
    assert re.fullmatch(r"\d\d-[a-z0-9-]+\.rules", RULES.name)
    assert int(RULES.name[:2]) > 60  # after 60-serial.rules, which makes /dev/serial/by-id


def test_every_key_and_operator_is_known(rules):
    assert rules
    for rule in rules:
        assert any(op in MATCH_OPS for _, _, op, _ in rule), f"a rule that matches all: {rule}"
        assert any(op in ASSIGN_OPS for _, _, op, _ in rule), f"a rule that does nothing: {rule}"
        for key, attr, op, _ in rule:
            if op in MATCH_OPS:
                assert key in MATCH_KEYS, f"{key} cannot be matched"
            else:
                assert key in ASSIGN_KEYS, f"{key} cannot be assigned"
            assert (attr is not None) == (key in KEYS_WITH_ATTRIBUTE), f"{key}{{{attr}}}"


def test_one_adapter_pinned_by_serial_gets_the_symlink_owner_and_mode(rules):
    symlink_rules = [rule for rule in rules if "SYMLINK" in fields(rule, ASSIGN_OPS)]
    [rule] = symlink_rules  # one adapter: no line that matches any adapter of a make
    matches, assigns = fields(rule, MATCH_OPS), fields(rule, ASSIGN_OPS)
    assert matches["SUBSYSTEM"] == "tty"
    assert (matches["ATTRS{idVendor}"], matches["ATTRS{idProduct}"]) == ("0403", "6001")
    # pinned by the adapter's serial number; the shipped placeholder matches no real adapter
    # until install.sh --adapter-serial (or the user) sets it
    assert matches["ATTRS{serial}"] == "SET-ADAPTER-SERIAL"
    assert assigns["SYMLINK"] == "wormd-rs485"
    assert [op for key, _, op, _ in rule if key == "SYMLINK"] == ["+="]  # keep other links
    assert (assigns["OWNER"], assigns["GROUP"], assigns["MODE"]) == ("wormd", "wormd", "0600")
    assert assigns["TAG"] == "systemd"  # makes the device unit wormd.service waits for
    assert assigns["ENV{ID_MM_DEVICE_IGNORE}"] == "1"


def test_the_rule_says_how_to_find_the_serial_number():
    text = RULES.read_text()
    assert "udevadm info --attribute-walk --name=/dev/ttyUSB0" in text
    assert "--adapter-serial" in text


def test_ftdi_latency_timer_is_one_ms(rules):
    [rule] = [rule for rule in rules if "ATTR{latency_timer}" in fields(rule, ASSIGN_OPS)]
    matches = fields(rule, MATCH_OPS)
    assert matches["SUBSYSTEM"] == "usb-serial"
    assert matches["DRIVER"] == "ftdi_sio"
    assert matches["ACTION"] == "add"
    assert fields(rule, ASSIGN_OPS)["ATTR{latency_timer}"] == "1"


def test_symlink_is_what_the_unit_opens_and_allows(rules):
    names = {fields(rule, ASSIGN_OPS).get("SYMLINK") for rule in rules}
    [name] = [name for name in names if name is not None]
    unit = UNIT.read_text()
    assert f"--port /dev/{name} " in unit
    assert re.search(rf"^DeviceAllow=/dev/{re.escape(name)} rw$", unit, re.MULTILINE)
    # The device unit name systemd derives from /dev/wormd-rs485 ("-" escaped as \x2d).
    escaped = "dev-" + name.replace("-", "\\x2d") + ".device"
    assert re.search(rf"^After=.*{re.escape(escaped)}", unit, re.MULTILINE)


def test_parser_rejects_garbage():
    with pytest.raises(AssertionError):
        parse_rules('SUBSYSTEM=="tty" SYMLINK+="x"\n')  # missing comma
    with pytest.raises(AssertionError):
        parse_rules("SUBSYSTEM==tty\n")  # unquoted value
