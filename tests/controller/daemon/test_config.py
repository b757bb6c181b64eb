"""The daemon's configuration: defaults, the deploy files, one-line errors naming the key path."""

from __future__ import annotations

import copy
import json
import os
import re
import textwrap
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.bus.bus import BusConfig
from controller.daemon.config import (
    SIM_PORT,
    Config,
    GripConfig,
    HealthConfig,
    LoopConfig,
    RobotConfig,
    ServoCalibration,
    config_as_dict,
    config_from_mapping,
    control_period_s,
    cycle_wire_time_s,
    known_keys,
    load_config,
    sim_url,
    with_overrides,
)
from controller.robot import health, segments
from sim.protocol_sim import DEFAULT_NAME, parse_url
from wormcore.errors import ConfigError
from wormcore.params import Course, Geometry

DEPLOY = Path(__file__).resolve().parents[3] / "deploy"


def write(tmp_path: Path, text: str, name: str = "wormd.yaml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def one_line_error(excinfo: pytest.ExceptionInfo[ConfigError]) -> str:
    message = str(excinfo.value)
    assert "\n" not in message, message
    return message


# ---------------------------------------------------------------------------------------------
# Defaults and the deploy files


def test_no_config_is_the_simulated_six_segment_robot() -> None:
    config = load_config(None)
    assert config == Config() == config_from_mapping(None) == config_from_mapping({})
    assert config.source is None
    assert config.bus.port == SIM_PORT and config.bus.is_sim
    assert config.robot.segments == 6
    assert config.robot.ids_by_segment()[0] == (1, 2, 3, 4)
    assert config.robot.ids_by_segment()[5] == (21, 22, 23, 24)
    assert config.robot.all_servo_ids() == tuple(range(1, 25))
    assert [config.robot.sign_of(i) for i in (5, 6, 7, 8)] == [1, -1, -1, 1]
    assert config.robot.offset_of(5) == 0.0
    assert config.robot.segment_of(24) == 5
    assert config.bus.bus_config() == BusConfig()
    url = parse_url(sim_url(config))
    assert url.name == "wormd"
    assert url.options == {
        "segments": 6,
        "seed": 0,
        "wire_time": True,
        "baud": 115200,
        "echo": False,
    }
    # 24 servos reading position and current at 115200 baud: about 59 ms on the line.
    assert cycle_wire_time_s(config) == pytest.approx(0.0593, abs=0.001)
    assert control_period_s(config) == pytest.approx(1.1 * cycle_wire_time_s(config))


@pytest.mark.parametrize("text", ["", "\n", "# nothing but a comment\n", "---\n"])
def test_an_empty_file_is_the_defaults(tmp_path: Path, text: str) -> None:
    path = write(tmp_path, text)
    config = load_config(path)
    assert config == Config()
    assert config.source == str(path)


def test_the_real_robot_config_loads() -> None:
    config = load_config(DEPLOY / "wormd.yaml")
    assert config.bus.port == "/dev/wormd-rs485"
    assert not config.bus.is_sim
    assert config.bus.baud == 115200 and config.bus.rs485 is False
    assert config.robot.ids_by_segment() == RobotConfig().ids_by_segment()
    assert sorted(config.robot.calibration) == list(range(1, 25))
    assert all(c == ServoCalibration(offset_deg=0.0) for c in config.robot.calibration.values())
    assert config.safety.on_shutdown == "hold"
    assert config.logging.format == "auto"
    assert config.grip.release_current_ma < config.grip.current_threshold_ma
    # The same file drives the simulator with --sim.
    assert with_overrides(config, sim=True).bus.port == SIM_PORT


def _leaf_paths(data: dict[str, Any], prefix: str = "") -> set[str]:
    paths: set[str] = set()
    for key, value in data.items():
        path = f"{prefix}{key}"
        # Mappings of sections recurse; robot.calibration is one key (a mapping by servo ID).
        if isinstance(value, dict) and path != "robot.calibration":
            paths |= _leaf_paths(value, f"{path}.")
        else:
            paths.add(path)
    return paths


def test_the_simulator_example_has_every_key_at_its_default_with_a_comment() -> None:
    path = DEPLOY / "wormd-sim.yaml"
    config = load_config(path)
    assert config == Config()
    text = path.read_text(encoding="utf-8")
    assert _leaf_paths(yaml.safe_load(text)) == set(known_keys())
    for line in text.splitlines():
        if re.match(r"^\s*\w+:\s*[^\s#]", line):
            assert " # " in line, f"no comment on: {line!r}"


# ---------------------------------------------------------------------------------------------
# Errors name the key path (and the file and line)

ERRORS = [
    (
        "unknown top-level key",
        "robt:\n  segments: 6\n",
        ":1: unknown key robt (did you mean robot?)",
    ),
    (
        "unknown nested key with suggestion",
        "grip:\n  treshold_ma: 400\n",
        ":2: unknown key grip.treshold_ma (did you mean grip.current_threshold_ma?)",
    ),
    (
        "key in the wrong section",
        "loop:\n  current_threshold_ma: 400\n",
        "unknown key loop.current_threshold_ma (did you mean grip.current_threshold_ma?)",
    ),
    (
        "unknown key without a close match",
        "gait:\n  zzz: 1\n",
        "unknown key gait.zzz (known keys of gait: default, step_timeout_s",
    ),
    (
        "wrong type",
        "loop:\n  period_s: fast\n",
        ":2: config key loop.period_s: expected a positive number of seconds, got 'fast'",
    ),
    (
        "bool for an int",
        "robot:\n  segments: true\n",
        "config key robot.segments: expected an integer in 3..31, got true",
    ),
    (
        "bool for a float",
        "grip:\n  current_threshold_ma: no\n",
        "config key grip.current_threshold_ma: expected a positive number of mA, got false",
    ),
    ("not finite", "gait:\n  step_timeout_s: .inf\n", "config key gait.step_timeout_s: expected"),
    (
        "string for a bool",
        "bus:\n  echo: 'maybe'\n",
        "config key bus.echo: expected true or false, got 'maybe'",
    ),
    (
        "float for an int",
        "socket:\n  max_clients: 2.5\n",
        "config key socket.max_clients: expected a positive integer, got 2.5",
    ),
    (
        "out of range",
        "bus:\n  retries: 11\n",
        ":2: config key bus.retries: expected an integer in 0..10, got 11",
    ),
    ("too few segments", "robot:\n  segments: 2\n", "config key robot.segments: expected"),
    (
        "not a servo baud rate",
        "bus:\n  baud: 12345\n",
        "config key bus.baud: expected one of 9600, 14400",
    ),
    (
        "bad literal",
        "safety:\n  on_shutdown: freeze\n",
        "config key safety.on_shutdown: expected one of 'hold', 'relax', got 'freeze'",
    ),
    (
        "bad literal with a suggestion",
        "logging:\n  level: INFO\n",
        "config key logging.level: expected one of 'debug', 'info', 'warning', 'error', "
        "got 'INFO' (did you mean 'info'?)",
    ),
    (
        "section is not a mapping",
        "grip: 500\n",
        ":1: config key grip: expected a mapping with keys such as current_threshold_ma",
    ),
    (
        "duplicate servo ID",
        "robot:\n  segments: 3\n  servo_ids:\n    - [1, 2, 3, 4]\n    - [5, 6, 7, 8]\n"
        "    - [9, 10, 11, 5]\n",
        ":6: config key robot.servo_ids[2][3]: servo ID 5 is already used by robot.servo_ids[1][0]",
    ),
    (
        "wrong count of IDs in a segment",
        "robot:\n  segments: 3\n  servo_ids: [[1, 2, 3, 4], [5, 6, 7], [9, 10, 11, 12]]\n",
        "config key robot.servo_ids[1]: expected the 4 servo IDs of segment 1",
    ),
    (
        "one list per segment",
        "robot:\n  servo_ids: [[1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12]]\n",
        "config key robot.servo_ids: expected 6 lists of 4 servo IDs",
    ),
    (
        "servo ID out of range",
        "robot:\n  segments: 3\n  servo_ids: [[1, 2, 3, 4], [5, 6, 7, 128], [9, 10, 11, 12]]\n",
        "config key robot.servo_ids[1][3]: expected a servo ID in 1..127, got 128",
    ),
    (
        "servo ID not an integer",
        "robot:\n  segments: 3\n  servo_ids: [[1, 2, 3, 4], [5, 6, 7, x], [9, 10, 11, 12]]\n",
        "config key robot.servo_ids[1][3]: expected an integer, got 'x'",
    ),
    (
        "calibration for an unknown ID",
        "robot:\n  calibration:\n    3: {offset_deg: 1.5}\n    99: {offset_deg: 0.0}\n",
        ":4: config key robot.calibration.99: no servo with ID 99 is configured "
        "(robot servo IDs: 1..24)",
    ),
    (
        "calibration sign",
        "robot:\n  calibration:\n    3: {sign: 2}\n",
        "config key robot.calibration.3.sign: expected +1 or -1",
    ),
    (
        "calibration key not an ID",
        "robot:\n  calibration:\n    near: {sign: 1}\n",
        "config key robot.calibration.near: expected an integer key, got 'near'",
    ),
    (
        "default sign",
        "robot:\n  signs: [1, -1, 0, 1]\n",
        "config key robot.signs[2]: expected +1 or -1, got 0",
    ),
    (
        "four default signs",
        "robot:\n  signs: [1, -1, -1]\n",
        "config key robot.signs: expected a list of 4 values, got 3",
    ),
    (
        "release at or above the threshold",
        "grip:\n  current_threshold_ma: 400\n  release_current_ma: 400\n",
        "config key grip.release_current_ma: must be below grip.current_threshold_ma (400 mA)",
    ),
    (
        "wormcore.params check becomes the section's key",
        "robot:\n  geometry:\n    min_angle_deg: 100\n    max_angle_deg: 90\n",
        "config key robot.geometry: need 0 <= min_angle_deg < max_angle_deg < 180, got 100.0, 90.0",
    ),
    (
        "course check",
        "sim:\n  course:\n    narrowings: [[1000, 500, 200]]\n",
        "config key sim.course: narrowing (1000.0, 500.0, 200.0): need x_start < x_end",
    ),
    (
        "narrowing of the wrong shape",
        "sim:\n  course:\n    narrowings: [[1000, 500]]\n",
        "config key sim.course.narrowings[0]: expected a list of 3 values, got 2",
    ),
    (
        "unknown register",
        "loop:\n  read_fields: [present_position, present_curent]\n",
        "config key loop.read_fields[1]: 'present_curent' is not a register of the present "
        "block (did you mean present_current?)",
    ),
    (
        "register outside the present block",
        "loop:\n  read_fields: [present_position, present_current, goal_position]\n",
        "config key loop.read_fields[2]: 'goal_position' is not a register of the present block",
    ),
    (
        "grip sensing needs the current",
        "loop:\n  read_fields: [present_position]\n",
        "config key loop.read_fields: must include present_current",
    ),
    (
        "period shorter than the line can carry",
        "loop:\n  period_s: 0.02\n",
        "config key loop.period_s: 0.02 s leaves no headroom over one control cycle on the line",
    ),
    (
        "period with no headroom over the line's time",
        "loop:\n  period_s: 0.06\n",
        "config key loop.period_s: 0.06 s leaves no headroom over one control cycle on the line "
        "(59.7 ms: 24 servos reading present_position, present_current at 115200 baud); the "
        "minimum is 0.0657 s",
    ),
    (
        "a retired key",
        "gait:\n  expanding_from_deg: 60\n",
        "unknown key gait.expanding_from_deg",
    ),
    (
        "simulator URL disagrees with the robot",
        "bus:\n  port: sim://wormd?segments=4\n",
        ":2: config key bus.port: sim://wormd?segments=4 asks for segments=4, but "
        "robot.segments is 6",
    ),
    (
        "bad simulator URL",
        "bus:\n  port: sim://wormd?legs=4\n",
        "config key bus.port: sim://wormd: unknown option 'legs'",
    ),
    (
        "simulator with other servo IDs",
        "robot:\n  segments: 3\n  servo_ids: [[1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 13]]\n",
        "config key robot.servo_ids: the simulator's servos have IDs 4k+1..4k+4",
    ),
    (
        "socket path too long for sun_path",
        f"socket:\n  path: /run/{'x' * 120}.sock\n",
        "config key socket.path: a Unix socket path has at most 107 bytes",
    ),
    ("empty path", "state_dir: ''\n", ":1: config key state_dir: expected a non-empty string"),
    (
        "YAML syntax error with line and column",
        "grip:\n  current_threshold_ma: [500\n  release_current_ma: 300\n",
        "wormd.yaml:3:",
    ),
    ("YAML syntax error: tab", "grip:\n\tconfirm_cycles: 2\n", "wormd.yaml:2:1: invalid YAML"),
    (
        "duplicate key",
        "grip:\n  confirm_cycles: 2\n  confirm_cycles: 3\n",
        "wormd.yaml:3:3: invalid YAML: found duplicate key 'confirm_cycles'",
    ),
    ("no Python objects", "grip: !!python/object:os.system {}\n", "wormd.yaml:1:7: invalid YAML"),
    (
        "top level is a list",
        "- robot\n- bus\n",
        "wormd.yaml: expected a mapping of sections (robot, bus,",
    ),
    ("top level is a scalar", "just words\n", "expected a mapping of sections"),
    (
        "the source is not a key",
        "source: elsewhere.yaml\n",
        "unknown key source (did you mean",
    ),
]


@pytest.mark.parametrize(
    ("text", "expected"), [case[1:] for case in ERRORS], ids=[case[0] for case in ERRORS]
)
def test_errors_name_the_key_path(tmp_path: Path, text: str, expected: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as excinfo:
        load_config(path)
    message = one_line_error(excinfo)
    assert message.startswith(str(path)), message
    assert expected in message, message


def test_errors_from_a_mapping_name_the_source_and_key() -> None:
    with pytest.raises(ConfigError) as excinfo:
        config_from_mapping({"loop": {"period_s": "fast"}}, source="from-test")
    assert str(excinfo.value) == (
        "from-test: config key loop.period_s: expected a positive number of seconds, got 'fast'"
    )
    with pytest.raises(ConfigError) as excinfo:
        config_from_mapping({"grip": {"treshold_ma": 400}})
    assert str(excinfo.value) == (
        "unknown key grip.treshold_ma (did you mean grip.current_threshold_ma?)"
    )


def test_a_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nowhere.yaml"
    with pytest.raises(ConfigError) as excinfo:
        load_config(path)
    assert one_line_error(excinfo) == f"config file {path} not found"


def test_an_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as excinfo:
        load_config(tmp_path)
    assert "is a directory" in one_line_error(excinfo)
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"grip:\n  confirm_cycles: \xff\xfe\n")
    with pytest.raises(ConfigError) as excinfo:
        load_config(binary)
    assert "not UTF-8" in one_line_error(excinfo)
    if os.geteuid() != 0:  # root reads anything
        locked = write(tmp_path, "grip: {}\n", "locked.yaml")
        locked.chmod(0)
        with pytest.raises(ConfigError) as excinfo:
            load_config(locked)
        assert one_line_error(excinfo).startswith(f"cannot read config file {locked}")


def test_direct_construction_checks_too() -> None:
    with pytest.raises(ValueError, match="release_current_ma: must be below"):
        GripConfig(release_current_ma=600.0)
    with pytest.raises(ValueError, match="period_s: expected a positive number of seconds"):
        LoopConfig(period_s=-1.0)


# ---------------------------------------------------------------------------------------------
# Values YAML spells in more than one way


@pytest.mark.parametrize("mode", ["0660", "'0660'", "'0o660'", "'660'", "432"])
def test_socket_mode_as_octal_string_or_integer(tmp_path: Path, mode: str) -> None:
    # Unquoted 0660 is YAML 1.1's octal integer 432; quoted it is a string read as octal.
    config = load_config(write(tmp_path, f"socket:\n  mode: {mode}\n"))
    assert config.socket.mode == 0o660
    assert config_as_dict(config)["socket"]["mode"] == "0660"


@pytest.mark.parametrize("mode", ["1000", "'0999'", "'rw-rw----'", "-1", "'0o'"])
def test_socket_mode_rejected(tmp_path: Path, mode: str) -> None:
    with pytest.raises(ConfigError, match=r"config key socket\.mode: expected a file mode"):
        load_config(write(tmp_path, f"socket:\n  mode: {mode}\n"))


def test_numbers_in_exponent_form_and_ints_for_floats(tmp_path: Path) -> None:
    # YAML 1.1 would read 1e-4 as a string.
    config = load_config(
        write(tmp_path, "bus:\n  return_delay_s: 1e-4\ngrip:\n  current_threshold_ma: 450\n")
    )
    assert config.bus.return_delay_s == 1e-4
    assert config.grip.current_threshold_ma == 450.0
    assert isinstance(config.grip.current_threshold_ma, float)


def test_calibration_and_custom_servo_ids(tmp_path: Path) -> None:
    text = """\
        bus:
          port: /dev/ttyUSB0
        robot:
          segments: 3
          servo_ids: [[11, 12, 13, 14], [21, 22, 23, 24], [31, 32, 33, 34]]
          calibration:
            12: {sign: 1, offset_deg: -2.5}
            "33": {offset_deg: 4}
    """
    robot = load_config(write(tmp_path, text)).robot
    assert robot.ids_by_segment() == ((11, 12, 13, 14), (21, 22, 23, 24), (31, 32, 33, 34))
    assert robot.sign_of(12) == 1  # calibrated
    assert robot.sign_of(13) == -1  # the position's default
    assert robot.offset_of(12) == -2.5
    assert robot.offset_of(33) == 4.0
    assert robot.offset_of(34) == 0.0
    assert robot.segment_of(31) == 2
    with pytest.raises(KeyError, match="servo ID 5 is not configured"):
        robot.sign_of(5)


def test_a_section_left_empty_is_its_defaults(tmp_path: Path) -> None:
    config = load_config(write(tmp_path, "grip:\nsim:\n  course:\nrobot:\n  calibration:\n"))
    assert config == Config()


def test_period_checks_and_the_simulator_without_wire_time() -> None:
    config = config_from_mapping({"loop": {"period_s": 0.02}, "sim": {"wire_time": False}})
    assert control_period_s(config) == 0.02
    fast = config_from_mapping({"sim": {"wire_time": False}})
    assert control_period_s(fast) == fast.loop.min_period_s
    slow = config_from_mapping({"loop": {"period_s": 0.1}, "bus": {"port": "/dev/ttyUSB0"}})
    assert control_period_s(slow) == 0.1


def test_faults_path_is_relative_to_the_config_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    conf = tmp_path / "conf"
    conf.mkdir()
    (conf / "faults.yaml").write_text("faults:\n  - {kind: dead, segment: 2}\n")
    path = write(conf, "sim:\n  faults: faults.yaml\n")
    monkeypatch.chdir(tmp_path)
    config = load_config(path)
    assert config.sim.faults == str(conf / "faults.yaml")
    assert parse_url(sim_url(config)).options["faults"] == str(conf / "faults.yaml")
    # The scenario is checked against this robot at start.
    (conf / "faults.yaml").write_text("faults:\n  - {kind: dead, segment: 6}\n")
    with pytest.raises(ConfigError, match=r"config key sim\.faults: .*no segment 6"):
        load_config(path)
    missing = write(conf, "sim:\n  faults: nowhere.yaml\n", "other.yaml")
    with pytest.raises(ConfigError, match=r"config key sim\.faults: .*nowhere\.yaml"):
        load_config(missing)


# ---------------------------------------------------------------------------------------------
# Command-line overrides and export


def test_with_overrides(tmp_path: Path) -> None:
    base = load_config(DEPLOY / "wormd.yaml")
    assert with_overrides(base) is base
    over = with_overrides(
        base, port="/dev/ttyUSB1", socket_path=tmp_path / "w.sock", state_dir=tmp_path
    )
    assert over.bus.port == "/dev/ttyUSB1"
    assert over.socket.path == str(tmp_path / "w.sock")
    assert over.state_dir == str(tmp_path)
    assert over.source == base.source
    assert over.robot == base.robot and over.grip == base.grip
    assert with_overrides(Config(), sim=True).bus.port == SIM_PORT
    assert with_overrides(base, port=Path("/dev/ttyS0")).bus.port == "/dev/ttyS0"
    with pytest.raises(ConfigError, match="not both"):
        with_overrides(base, port="/dev/ttyUSB1", sim=True)
    with pytest.raises(ConfigError, match=r"config key bus\.port: expected .*\(with --port\)"):
        with_overrides(base, port="")
    custom = config_from_mapping(
        {
            "bus": {"port": "/dev/ttyUSB0"},
            "robot": {"segments": 3, "servo_ids": [[4, 3, 2, 1], [5, 6, 7, 8], [9, 10, 11, 12]]},
        }
    )
    with pytest.raises(ConfigError, match=r"config key robot\.servo_ids: .*\(with --sim\)"):
        with_overrides(custom, sim=True)


def test_config_as_dict_round_trips() -> None:
    assert config_from_mapping(config_as_dict(Config())) == Config()
    config = Config(
        robot=RobotConfig(
            segments=3,
            calibration={2: ServoCalibration(sign=1, offset_deg=-1.5)},
            geometry=Geometry(link_length_mm=55.0),
        ),
        loop=LoopConfig(read_fields=("present_position", "present_current", "present_voltage")),
    )
    config = config_from_mapping(
        {**config_as_dict(config), "sim": {"course": {"narrowings": [[100, 200, 180.0]]}}}
    )
    assert config.sim.course == Course(narrowings=((100.0, 200.0, 180.0),))
    as_dict = config_as_dict(config)
    assert config_from_mapping(as_dict) == config
    through_json = json.loads(json.dumps(as_dict))
    assert through_json == as_dict
    assert config_from_mapping(through_json) == config
    assert config_from_mapping(yaml.safe_load(yaml.safe_dump(as_dict))) == config


# ---------------------------------------------------------------------------------------------
# Garbage never escapes as anything but a ConfigError

_SECTIONS = ("", "robot", "robot.geometry", "bus", "loop", "grip", "sim", "sim.course")
_INTERESTING: list[object] = [
    "0660",
    "1e-4",
    "sim://wormd?segments=4",
    "sim://[",
    "sim://wormd",
    "",
    "\0",
    "present_voltage",
    "hold",
    "info",
    2**70,
    10**400,
    -1,
    0,
    1,
    3,
    127,
    128,
    float("nan"),
    float("inf"),
    [1, 2, 3, 4],
    [[1, 2, 3, 4]],
    {"1": {"sign": -1}},
    {3: {"offset_deg": 1}},
    {"offset_deg": 1},
]
_scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats()
    | st.text(max_size=12)
    | st.sampled_from(_INTERESTING)
)
_garbage = st.recursive(
    _scalars,
    lambda children: (
        st.lists(children, max_size=5)
        | st.dictionaries(st.text(max_size=8) | st.integers(0, 40), children, max_size=4)
    ),
    max_leaves=12,
)


def _outcome(load: Callable[[], Config]) -> Config | ConfigError:
    """The config, or the ConfigError (any other exception fails the test)."""
    try:
        return load()
    except ConfigError as exc:
        return exc


def _put(data: dict[Any, Any], key: str, value: object) -> object:
    if not key:
        return value
    *parents, leaf = key.split(".")
    node = data
    for part in parents:
        child = node.get(part)
        if not isinstance(child, dict):
            child = node[part] = {}
        node = child
    node[leaf] = value
    return data


_DEFAULTS = config_as_dict(Config())


def _default_at(key: str) -> object:
    node: Any = _DEFAULTS
    for part in filter(None, key.split(".")):
        node = node[part]
    return node


# A key with garbage, or with its default value (so that some configs load and round-trip).
_entries = st.sampled_from((*known_keys(), *_SECTIONS)).flatmap(
    lambda key: st.tuples(st.just(key), _garbage | st.just(_default_at(key)))
)


@settings(max_examples=300, derandomize=True, deadline=None)
@given(st.lists(_entries, max_size=4))
def test_garbage_at_known_keys_loads_or_is_a_config_error(
    entries: list[tuple[str, object]],
) -> None:
    data: object = {}
    for key, value in entries:
        data = _put(data if isinstance(data, dict) else {}, key, copy.deepcopy(value))
    outcome = _outcome(lambda: config_from_mapping(data))
    if isinstance(outcome, ConfigError):
        assert "\n" not in str(outcome)
    else:
        assert config_from_mapping(config_as_dict(outcome)) == outcome


@settings(
    max_examples=150,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(st.text(alphabet=st.sampled_from(list("grip:_ \n\t-[]{},'\"#&*!|>0159.e")), max_size=60))
def test_garbage_yaml_loads_or_is_a_config_error(tmp_path: Path, text: str) -> None:
    path = tmp_path / "garbage.yaml"
    path.write_text(text, encoding="utf-8")
    outcome = _outcome(lambda: load_config(path))
    if isinstance(outcome, ConfigError):
        assert "\n" not in str(outcome)


def test_the_simulators_control_socket_is_for_a_separate_simulator_only() -> None:
    config = config_from_mapping(
        {"bus": {"port": "/dev/pts/7"}, "sim": {"control_socket": "/tmp/sim.sock"}}
    )
    assert config.sim.control_socket == "/tmp/sim.sock"
    assert config_from_mapping({}).sim.control_socket is None
    with pytest.raises(ConfigError) as caught:
        config_from_mapping({"sim": {"control_socket": "/tmp/sim.sock"}})  # on sim://wormd
    assert str(caught.value).startswith("config key sim.control_socket: is for a separate")
    assert "leave it null" in str(caught.value)
    for bad in ("", 3):
        with pytest.raises(ConfigError, match=r"config key sim\.control_socket: expected a non-"):
            config_from_mapping({"bus": {"port": "/dev/pts/7"}, "sim": {"control_socket": bad}})


# ---------------------------------------------------------------------------------------------
# Sections owned by the components


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (
            "health:\n  dead_missed: 3\n",
            ":2: unknown key health.dead_missed (did you mean health.dead_missed_cycles?)",
        ),
        (
            "grip:\n  zzz: 1\n",
            ":2: unknown key grip.zzz (known keys of grip: current_threshold_ma,",
        ),
        (
            "robot:\n  calibration:\n    3: {ofset_deg: 1}\n",
            ":3: unknown key robot.calibration.3.ofset_deg (did you mean "
            "robot.calibration.3.offset_deg?)",
        ),
        (
            "health:\n  window_cycles: 1\n",
            ":2: config key health.window_cycles: expected an integer >= 2, got 1",
        ),
        (
            "grip:\n  release_current_ma: 300\n",
            ":2: config key grip.release_current_ma: must be below grip.current_threshold_ma",
        ),
    ],
)
def test_a_component_owned_section_is_named_by_its_full_key_path(
    tmp_path: Path, text: str, expected: str
) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as excinfo:
        load_config(path)
    assert one_line_error(excinfo).startswith(f"{path}{expected}")


def test_each_section_type_is_its_owners() -> None:
    assert GripConfig is segments.GripConfig and RobotConfig is segments.RobotConfig
    assert ServoCalibration is segments.ServoCalibration
    assert HealthConfig is health.HealthConfig
    assert Config().health == health.HealthConfig() and Config().grip == segments.GripConfig()


def test_a_sim_url_without_a_name_opens_the_simulators_default_robot() -> None:
    config = config_from_mapping({"bus": {"port": "sim://"}})
    assert parse_url(sim_url(config)).name == DEFAULT_NAME == parse_url("sim://").name
    assert sim_url(config).startswith(f"sim://{DEFAULT_NAME}?segments=6&")


def test_a_huge_integer_is_a_config_error_not_a_crash() -> None:
    with pytest.raises(ConfigError, match=r"robot\.segments"):
        config_from_mapping({"robot": {"segments": 10**400}})
