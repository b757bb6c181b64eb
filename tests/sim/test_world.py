"""A simulated world unlike the onboard model (sim.world): each knob as the host reads it through
the real codec, set-id and baud changes end to end, collisions, and the loading errors."""

from __future__ import annotations

import dataclasses
import select
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from controller.daemon.config import backend_context, config_from_mapping
from sim import protocol_sim
from sim.backend import SimBackend
from sim.clock import ManualClock
from sim.robot import SimRobot, collide
from sim.scenario import load_scenario_file
from sim.world import ServoWorld, World, check_world, load_world, world_from_mapping
from tests.processes import wormsim_command
from wormcore import protocol as p
from wormcore.errors import ConfigError, ProtocolError
from wormcore.layout import DEFAULT_CALIBRATION, default_servo_ids
from wormcore.params import Course, RobotParams, ServoSpec

WALL_DEG = 73.74  # the 250 mm wall's contact angle
ACK = bytes((p.ACK_BYTE,))


def make(world: World | None = None, n_segments: int = 2, **kwargs) -> tuple[SimRobot, ManualClock]:
    clock = ManualClock()
    return SimRobot(RobotParams(n_segments=n_segments), clock=clock, world=world, **kwargs), clock


def torque_on(robot: SimRobot, servo_id: int = p.BROADCAST_ID) -> None:
    robot.handle(p.write_register(servo_id, "torque_enable", p.TorqueMode.ON))


def drive_segment(robot: SimRobot, clock: ManualClock, k: int, angle_deg: float, s: float) -> None:
    goals = {
        robot.servo_ids[k][slot]: c.servo_deg(angle_deg)
        for slot, c in enumerate(DEFAULT_CALIBRATION)
    }
    robot.handle(p.goal_positions(goals))
    clock.advance(s)
    robot.advance_to(clock.now())


def present(robot: SimRobot, servo_id: int) -> p.PresentState:
    reply = p.decode_reply(robot.handle(p.read_block(servo_id, p.ReplySelect.PRESENT)))
    assert reply.servo_id == servo_id
    return p.decode_present(reply)


def rom(robot: SimRobot, servo_id: int) -> dict[str, float]:
    return p.decode_reply(robot.handle(p.read_block(servo_id, p.ReplySelect.ROM))).fields()


def ping(servo_id: int) -> bytes:
    """Futaba's ACK request: Flags 0x01, Adr FF, Len 0, Cnt 0 (the codec's short packet)."""
    return p.CommandPacket(servo_id, int(p.ReplySelect.ACK), 0xFF, 0, 0, b"").encode()


def flash(servo_id: int) -> bytes:
    return p.CommandPacket(servo_id, int(p.CommandFlag.WRITE_FLASH), 0xFF, 0, 0, b"").encode()


def reboot(servo_id: int) -> bytes:
    return p.CommandPacket(servo_id, int(p.CommandFlag.REBOOT), 0xFF, 0, 0, b"").encode()


def pressed(world: World | None, angle_deg: float = 80.0) -> dict[int, p.PresentState]:
    """Segment 0 driven past the wall for a second: every servo's present values."""
    robot, clock = make(world)
    torque_on(robot)
    drive_segment(robot, clock, 0, angle_deg, 1.0)
    return {sid: present(robot, sid) for sid in robot.servo_ids[0]}


# ---------------------------------------------------------------------------------------------
# The default world is today's simulator


def test_the_default_world_is_todays_simulator():
    assert World.default() == World() and World().is_default
    plain, plain_clock = make(None)
    world, world_clock = make(World())
    assert world.params == plain.params == RobotParams(n_segments=2)
    script = [
        p.write_register(p.BROADCAST_ID, "torque_enable", p.TorqueMode.ON),
        p.goal_positions({1: 45.0, 2: -45.0, 3: -45.0, 4: 45.0, 5: 10.0}),
        *(p.read_block(sid, p.ReplySelect.PRESENT) for sid in range(1, 9)),
        p.read_block(3, p.ReplySelect.ROM),
        ping(2),
    ]
    for _ in range(3):
        for request in script:
            assert world.handle(request) == plain.handle(request)
        plain_clock.advance(0.25)
        world_clock.advance(0.25)
    assert world.segment_angles_deg == plain.segment_angles_deg


# ---------------------------------------------------------------------------------------------
# Servo physics and per-servo differences


def test_the_worlds_servo_physics_replace_the_model():
    idle = dataclasses.replace(ServoSpec(), idle_current_ma=80.0)
    robot, _ = make(World(servo=idle))
    assert robot.params.servo == idle
    assert present(robot, 1).current_ma == 80  # idle, torque off
    soft = dataclasses.replace(ServoSpec(), stiffness_nm_per_deg=0.075)
    model = pressed(None)
    half = pressed(World(servo=soft))
    for sid in model:  # half the stiffness: half the load current at the same press depth
        assert half[sid].position_deg == model[sid].position_deg  # the wall holds both
        assert half[sid].current_ma - 45 == pytest.approx((model[sid].current_ma - 45) / 2, abs=1)


def test_current_gain_2_doubles_the_load_current_of_a_press():
    model = pressed(None)
    gained = pressed(World(servos={1: ServoWorld(current_gain=2.0)}))
    assert model[1].current_ma - 45 > 300  # a real press
    assert gained[1].current_ma - 45 == pytest.approx(2 * (model[1].current_ma - 45), abs=1)
    assert gained[2].current_ma == model[2].current_ma  # its siblings read as the model says
    assert gained[1].position_deg == model[1].position_deg  # the mechanism is the same


def test_current_offset_adds_while_torque_is_on():
    robot, clock = make(World(servos={5: ServoWorld(current_offset_ma=300.0)}))
    clock.advance(0.05)
    assert present(robot, 5).current_ma == 45  # torque off: nothing fights
    torque_on(robot)
    clock.advance(0.05)
    assert present(robot, 5).current_ma == 345  # on, at rest, no load: idle + 300
    assert present(robot, 6).current_ma == 45


def test_idle_current_of_one_servo():
    robot, _ = make(World(servos={3: ServoWorld(idle_current_ma=120.0)}))
    assert present(robot, 3).current_ma == 120
    assert present(robot, 4).current_ma == 45


def test_zero_offset_6_shows_as_a_6_degree_position_difference():
    robot, clock = make(World(servos={1: ServoWorld(zero_offset_deg=6.0)}))
    assert present(robot, 1).position_deg == pytest.approx(6.0)
    assert present(robot, 4).position_deg == pytest.approx(0.0)  # same sign, same segment
    # an uncalibrated host drives every servo of segment 0 to 40 deg: servo 1 fights the rest
    torque_on(robot)
    drive_segment(robot, clock, 0, 40.0, 1.0)
    assert present(robot, 1).position_deg - present(robot, 4).position_deg == pytest.approx(6.0)
    assert present(robot, 1).current_ma > 200  # pushed back by its three siblings


def goal_register(robot: SimRobot, servo_id: int) -> float:
    return p.decode_reply(robot.handle(p.read_memory(servo_id, 0x1E, 2))).fields()["goal_position"]


def torque_on_after_a_reboot(world: World) -> tuple[float, float]:
    """Segment 0 at 40 deg, torque off, servo 1 rebooted, then its torque on alone: its goal
    register before, and where its shaft is 0.2 s later (it stood at 20 deg)."""
    robot, clock = make(world)
    torque_on(robot)
    drive_segment(robot, clock, 0, 40.0, 0.5)
    robot.handle(p.write_register(p.BROADCAST_ID, "torque_enable", p.TorqueMode.OFF))
    robot.handle(reboot(1))
    assert present(robot, 1).position_deg == pytest.approx(20.0)
    goal = goal_register(robot, 1)
    torque_on(robot, 1)
    clock.advance(0.2)
    return goal, present(robot, 1).position_deg


def test_power_on_goal_zero_makes_torque_on_move_the_shaft_toward_zero():
    goal, after = torque_on_after_a_reboot(World(power_on_goal="zero"))
    assert goal == 0.0
    assert after < 1.0  # it jumped back toward 0 at full speed
    robot, _ = make(World(power_on_goal="zero", servos={1: ServoWorld(zero_offset_deg=20.0)}))
    assert present(robot, 1).position_deg == pytest.approx(20.0)
    assert goal_register(robot, 1) == 0.0  # at power-on too


def test_power_on_goal_present_holds_where_the_shaft_is():
    goal, after = torque_on_after_a_reboot(World())
    assert goal == pytest.approx(20.0)
    assert after == pytest.approx(20.0)


def test_a_wide_course_puts_the_wall_out_of_reach():
    model = pressed(None, 100.0)
    wide = pressed(World(course=Course(wall_width_mm=600.0)), 100.0)
    assert model[1].position_deg == pytest.approx(WALL_DEG / 2, abs=0.1)
    assert wide[1].position_deg == pytest.approx(50.0)  # no wall: it turns all the way
    assert wide[1].current_ma == 45 and model[1].current_ma > 1500


# ---------------------------------------------------------------------------------------------
# The line: latency, echo, power


def test_reply_latency_delays_every_reply():
    robot, clock = make(World(reply_latency_s=0.002))
    request = p.read_block(1, p.ReplySelect.PRESENT)
    [(delay, reply)] = robot.process(request)
    assert delay == pytest.approx(0.002) and len(reply) == 26
    assert robot.handle(request) == b""  # held back on the clock
    clock.advance(0.0019)
    assert robot.poll() == b""
    clock.advance(0.0002)
    assert p.decode_reply(robot.poll()).servo_id == 1


def test_an_echoing_adapter_returns_the_request_first_whatever_the_config_says():
    request = p.read_block(1, p.ReplySelect.PRESENT)
    robot, _ = make(World(echo=True), echo=False)  # bus.echo false: a misconfiguration
    out = robot.handle(request)
    assert out[: len(request)] == request
    assert p.decode_reply(out[len(request) :]).servo_id == 1
    quiet, _ = make(World(echo=False), echo=True)  # the config says echo, the adapter does not
    assert p.decode_reply(quiet.handle(request)).servo_id == 1
    assert quiet.echo and not quiet.adapter_echo


def test_unpowered_servos_are_silent_but_an_echo_still_echoes():
    robot, _ = make(World(powered=False, echo=True))
    request = p.read_block(1, p.ReplySelect.PRESENT)
    assert robot.handle(request) == request  # the adapter's echo alone
    assert robot.handle(ping(1)) == ping(1)
    torque_on(robot)  # heard by nobody
    robot.powered = True
    out = robot.handle(request)
    assert p.decode_reply(out[len(request) :]).servo_id == 1
    assert robot.handle(ping(2)) == ping(2) + ACK
    robot.powered = False
    assert robot.handle(ping(1)) == ping(1)


def test_power_returning_is_a_power_on():
    robot, _ = make(World(power_on_goal="zero", servos={2: ServoWorld(zero_offset_deg=-10.0)}))
    torque_on(robot)
    robot.powered = False
    assert robot.servo(2).torque_mode is p.TorqueMode.OFF  # no power, no torque
    robot.powered = True
    fields = p.decode_reply(robot.handle(p.read_block(2, p.ReplySelect.RAM))).fields()
    assert fields["torque_enable"] == p.TorqueMode.OFF and fields["goal_position"] == 0.0


# ---------------------------------------------------------------------------------------------
# Baud rates


def test_servos_answer_only_at_their_baud():
    robot, _ = make(World(servo_baud=57600))
    assert robot.line_baud == 115200
    assert robot.handle(ping(1)) == b""  # wrong baud: silence
    assert robot.handle(p.read_block(1, p.ReplySelect.PRESENT)) == b""
    robot.line_baud = 57600
    assert robot.handle(ping(1)) == ACK
    assert rom(robot, 1)["baud_rate_code"] == 0x05


def test_the_default_world_hears_any_baud_and_reports_the_configured_one():
    robot, _ = make(None, baud=57600)
    assert rom(robot, 1)["baud_rate_code"] == 0x05
    robot.line_baud = 9600  # as today: the servos follow whatever the host opened at
    assert robot.handle(ping(1)) == ACK


@pytest.fixture
def sim_ports() -> Iterator[list[protocol_sim.Serial]]:
    protocol_sim.install()
    before = set(protocol_sim._registry)
    opened: list[protocol_sim.Serial] = []
    yield opened
    for port in opened:
        port.close()
    for name in set(protocol_sim._registry) - before:
        protocol_sim.unregister(name)


def exchange(port: protocol_sim.Serial, request: bytes, size: int) -> bytes:
    """The manual clock answers at once: the reply is in the pipe when write returns."""
    port.reset_input_buffer()
    port.write(request)
    return port.read(size)


def test_a_baud_change_end_to_end_through_the_url_handler(sim_ports):
    robot, clock = make(None)
    protocol_sim.register_robot("baud-change", robot)
    port = serial.serial_for_url("sim://baud-change", baudrate=115200, timeout=0)
    assert isinstance(port, protocol_sim.Serial)
    sim_ports.append(port)
    assert robot.line_baud == 115200
    # servo 1 to 460800: write 0x06 = 0x0A, flash (deaf for a second), reboot
    assert exchange(port, p.write(1, 0x06, bytes((0x0A,))), 1) == b""
    assert exchange(port, flash(1), 1) == b""
    assert exchange(port, ping(1), 1) == b""  # busy writing its flash
    clock.advance(1.0)
    assert exchange(port, ping(1), 1) == ACK  # still at 115200 until it reboots
    assert exchange(port, reboot(1), 1) == b""
    assert exchange(port, ping(1), 1) == b""  # now it listens at 460800 only
    assert exchange(port, ping(2), 1) == ACK  # the others at 115200
    port.baudrate = 460800  # the host reopens the line at the new rate
    assert robot.line_baud == 460800
    assert exchange(port, ping(1), 1) == ACK
    assert exchange(port, ping(2), 1) == b""  # an interrupted change: the rest at the old rate
    reply = p.decode_reply(exchange(port, p.read_block(1, p.ReplySelect.ROM), 38))
    assert reply.fields()["baud_rate_code"] == 0x0A
    assert robot.pending_reply_time(26, 8) == pytest.approx(34 * 10 / 460800 + 100e-6)


def test_a_baud_change_without_a_flash_is_lost_at_a_power_cycle():
    robot, _ = make(None)
    robot.handle(p.write(1, 0x06, bytes((0x0A,))))
    robot.handle(reboot(1))  # the ROM comes back from flash: still 115200
    assert robot.handle(ping(1)) == ACK
    assert rom(robot, 1)["baud_rate_code"] == 0x07


def test_set_id_end_to_end():
    robot, clock = make(None)
    assert robot.handle(p.write_register(1, "servo_id", 30)) == b""
    assert robot.handle(ping(1)) == b""  # the new ID takes effect at once
    assert robot.handle(ping(30)) == ACK
    robot.handle(flash(30))
    assert robot.handle(ping(30)) == b""  # deaf while it writes its flash
    clock.advance(1.0)
    robot.handle(reboot(30))
    assert robot.handle(ping(30)) == ACK and robot.handle(ping(1)) == b""
    assert rom(robot, 30)["servo_id"] == 30
    assert robot.servo_ids[0] == [30, 2, 3, 4]  # the robot re-indexed it
    robot.powered = False
    robot.powered = True  # kept across a power cycle: it was flashed
    assert robot.handle(ping(30)) == ACK and robot.handle(ping(1)) == b""


def test_set_id_without_a_flash_is_lost_at_a_reboot():
    robot, _ = make(None)
    robot.handle(p.write_register(1, "servo_id", 30))
    robot.handle(reboot(30))
    assert robot.handle(ping(1)) == ACK and robot.handle(ping(30)) == b""


# ---------------------------------------------------------------------------------------------
# The IDs the servos really have


def test_duplicate_ids_give_a_corrupt_reply():
    robot, _ = make(World(servo_ids=((1, 1, 3, 4),)))
    read = robot.handle(p.read_block(1, p.ReplySelect.PRESENT))
    with pytest.raises(ProtocolError):
        p.decode_reply(read)  # two servos answered at once: garbled, not two clean packets
    assert robot.handle(ping(1)) not in (ACK, ACK + ACK, b"")
    assert robot.handle(p.read_block(3, p.ReplySelect.PRESENT)) != b""  # the rest are fine
    torque_on(robot, 1)  # a write reaches both
    assert [s.torque_mode for s in robot.servos[:2]] == [p.TorqueMode.ON] * 2


def test_collide_garbles_even_equal_replies():
    reply = p.reply(1, 0x2A, bytes(18))
    assert collide([(reply, 0)]) == reply
    assert collide([(ACK, 0), (ACK, 1)]) != ACK
    garbled = collide([(reply, 0), (reply, 1)])
    assert garbled != reply
    with pytest.raises(ProtocolError):
        p.decode_reply(garbled)


def test_missing_servos_never_answer():
    robot, clock = make(World(servo_ids=((1, None, 3),)))  # servo 4 and segment 1: missing too
    assert robot.handle(ping(2)) == b"" and robot.handle(ping(4)) == b""
    assert all(robot.handle(ping(sid)) == b"" for sid in range(5, 9))
    assert robot.handle(ping(1)) == ACK and robot.handle(ping(3)) == ACK
    torque_on(robot)
    drive_segment(robot, clock, 0, 40.0, 1.0)  # the missing ones stay limp
    assert robot.segment_angles_deg[0] == pytest.approx(40.0)
    assert robot.servo_states()[1].torque_mode is p.TorqueMode.OFF


def test_an_extra_servo_answers_but_is_no_part_of_the_mechanism():
    robot, clock = make(World(extra_servo_ids=(50,)))
    assert robot.handle(ping(50)) == ACK
    assert rom(robot, 50)["servo_id"] == 50
    torque_on(robot, 50)
    robot.handle(p.goal_positions({50: 30.0}))
    clock.advance(0.5)
    assert present(robot, 50).position_deg == pytest.approx(30.0)  # it turns, free
    assert robot.segment_angles_deg == (0.0, 0.0)
    assert len(robot.servo_states()) == 8


# ---------------------------------------------------------------------------------------------
# Loading: every error names the key


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"latency_s": 0.1}, "unknown key world.latency_s (did you mean world.reply_latency_s?)"),
        (
            {"servos": {5: {"current_gain": -1}}},
            "config key world.servos.5.current_gain: expected a number >= 0, got -1",
        ),
        ({"servos": {5: {"gain": 2}}}, "unknown key world.servos.5.gain"),
        ({"servos": {200: {}}}, "config key world.servos.200: expected an ID in 1..127"),
        ({"servo_baud": 100000}, "config key world.servo_baud: expected one of 9600, 14400"),
        ({"power_on_goal": "Zero"}, "world.power_on_goal: expected one of 'present', 'zero'"),
        ({"echo": "yes"}, "config key world.echo: expected true or false, got 'yes'"),
        ({"reply_latency_s": -0.001}, "config key world.reply_latency_s: expected a number"),
        ({"servo_ids": [[1, 2, 3, 4, 5]]}, "config key world.servo_ids[0]: a segment has 4"),
        ({"servo_ids": [[1, 0]]}, "config key world.servo_ids[0][1]: expected an ID in 1..127"),
        ({"extra_servo_ids": [128]}, "config key world.extra_servo_ids[0]: expected an ID"),
        (
            {"servo": {"stall_current_ma": 30}},
            "config key world.servo.stall_current_ma: expected more than idle_current_ma (45)",
        ),
        ({"servo": {"stiffness_nm_per_deg": 0}}, "world.servo: stiffness_nm_per_deg must be > 0"),
        ({"course": {"wall_width_mm": "wide"}}, "config key world.course.wall_width_mm"),
        ([1, 2], "config key world: expected a mapping"),
    ],
)
def test_world_errors_name_the_key(data, message):
    with pytest.raises(ConfigError) as info:
        world_from_mapping(data)
    assert message in str(info.value)


def test_a_world_from_a_mapping():
    world = world_from_mapping(
        {
            "servo": {"idle_current_ma": 60, "stiffness_nm_per_deg": 0.3},
            "servos": {"5": {"current_gain": 2, "zero_offset_deg": -6}},
            "reply_latency_s": 0.003,
            "echo": True,
            "power_on_goal": "zero",
            "powered": False,
            "servo_baud": 460800,
            "servo_ids": [[1, 1, None, 4], [5]],
            "extra_servo_ids": [40],
            "course": {"wall_width_mm": 400},
        }
    )
    assert world.servo == dataclasses.replace(
        ServoSpec(), idle_current_ma=60.0, stiffness_nm_per_deg=0.3
    )
    assert world.servos == {5: ServoWorld(current_gain=2.0, zero_offset_deg=-6.0)}
    assert world.servo_ids == ((1, 1, None, 4), (5,))
    assert world.extra_servo_ids == (40,)
    assert world.course == Course(wall_width_mm=400.0)
    assert (world.echo, world.powered, world.power_on_goal) == (True, False, "zero")
    assert world_from_mapping(None) == World()


def test_load_world_files(tmp_path: Path):
    nested = tmp_path / "nested.yaml"
    nested.write_text("world:\n  reply_latency_s: 0.001\n  servos: {3: {current_gain: 0.5}}\n")
    bare = tmp_path / "bare.yaml"
    bare.write_text("reply_latency_s: 0.001\nservos: {3: {current_gain: 0.5}}\n")
    assert (
        load_world(nested)
        == load_world(bare)
        == World(reply_latency_s=0.001, servos={3: ServoWorld(current_gain=0.5)})
    )
    bad = tmp_path / "bad.yaml"
    bad.write_text("world:\n  servos:\n    3: {current_gain: x}\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml:3: config key world\.servos\.3\.current"):
        load_world(bad)
    with pytest.raises(ConfigError, match=r"world file .*missing\.yaml not found"):
        load_world(tmp_path / "missing.yaml")


def test_a_world_must_fit_the_robot():
    ids = range(1, 9)
    check_world(World(servos={8: ServoWorld()}), 2, ids)
    with pytest.raises(
        ConfigError, match=r"world\.servos\.9: no servo in the place of ID 9 \(IDs: 1\.\.8\)"
    ):
        check_world(World(servos={9: ServoWorld()}), 2, ids)
    with pytest.raises(ConfigError, match=r"world\.servo_ids: 3 segments given, the robot has 2"):
        check_world(World(servo_ids=((1,), (2,), (3,))), 2, ids)
    with pytest.raises(ValueError, match=r"world\.servos\.9"):
        make(World(servos={9: ServoWorld()}))


def test_a_scenario_takes_a_world(tmp_path: Path):
    good = tmp_path / "good.yaml"
    good.write_text("segments: 2\nworld:\n  servos: {8: {current_gain: 2}}\n")
    assert load_scenario_file(good)["world"] == {"servos": {8: {"current_gain": 2}}}
    bad = tmp_path / "bad.yaml"
    bad.write_text("segments: 2\nworld:\n  servos: {9: {current_gain: 2}}\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: config key world\.servos\.9: no servo"):
        load_scenario_file(bad)
    typo = tmp_path / "typo.yaml"
    typo.write_text("world:\n  powerd: false\n")
    with pytest.raises(ConfigError, match=r"typo\.yaml: unknown key world\.powerd"):
        load_scenario_file(typo)


# ---------------------------------------------------------------------------------------------
# The daemon's sim.world: the backend builds its robot in it


@dataclasses.dataclass(frozen=True)
class Context:
    options: dict[str, object]
    baud: int = 115200
    echo: bool = False
    world: RobotParams = dataclasses.field(default_factory=lambda: RobotParams(n_segments=2))
    servo_ids: tuple[tuple[int, ...], ...] = default_servo_ids(2)


def test_the_backend_builds_the_robot_in_sim_world(tmp_path: Path):
    path = tmp_path / "world.yaml"
    path.write_text("world:\n  echo: true\n  servos: {2: {current_offset_ma: 100}}\n")
    robot = SimBackend.build_robot(Context({"world": str(path)}))
    assert robot.adapter_echo and not robot.echo
    assert robot.world.servo_world(2).current_offset_ma == 100.0
    assert SimBackend.build_robot(Context({})).world == World(servo_baud=115200)  # the line's
    backend = SimBackend()
    assert backend.check("sim://w", Context({"world": str(path)})) == []
    path.write_text("world:\n  servos: {12: {current_offset_ma: 100}}\n")
    [problem] = backend.check("sim://w", Context({"world": str(path)}))
    assert problem.key == "sim.world" and "world.servos.12: no servo" in problem.message


def test_the_daemons_sim_world_is_checked_with_the_config(tmp_path: Path):
    path = tmp_path / "world.yaml"
    path.write_text("world:\n  servos: {3: {current_gain: 2}}\n")
    config = config_from_mapping({"sim": {"world": str(path)}})
    assert config.sim.world == str(path)
    assert backend_context(config, "sim").options["world"] == str(path)
    path.write_text("world:\n  servos: {30: {current_gain: 2}}\n")
    with pytest.raises(ConfigError, match=r"config key sim\.world: .*world\.yaml: config key "):
        config_from_mapping({"sim": {"world": str(path)}})
    path.write_text("world:\n  servos:\n    3: {current_gain: x}\n")
    with pytest.raises(ConfigError, match=r"world\.yaml:3: config key world\.servos\.3\.current"):
        config_from_mapping({"sim": {"world": str(path)}})


# ---------------------------------------------------------------------------------------------
# wormsim --pty --world: the line's baud is the terminal's


@pytest.mark.timeout(20)
def test_wormsim_pty_world_and_the_terminals_baud(processes, tmp_path: Path):
    world = tmp_path / "world.yaml"
    world.write_text("world:\n  servo_baud: 57600\n  servos: {1: {zero_offset_deg: 6}}\n")
    proc, path = processes.wormsim("--pty", "--segments", "1", "--world", str(world))
    with serial.Serial(path, 115200, timeout=0.3) as port:
        port.write(ping(1))
        assert port.read(1) == b""  # the servos listen at 57600
        port.baudrate = 57600
        port.write(p.read_block(1, p.ReplySelect.PRESENT))
        assert select.select([port.fileno()], [], [], 2.0)[0]
        state = p.decode_present(p.decode_reply(port.read(26)))
        assert state.position_deg == pytest.approx(6.0)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=5)
    assert proc.returncode == 0


def test_wormsim_refuses_a_bad_world_in_one_line(tmp_path: Path):
    world = tmp_path / "world.yaml"
    world.write_text("world:\n  servos: {9: {current_gain: 2}}\n")
    result = subprocess.run(
        wormsim_command("--pty", "--segments", "2", "--world", str(world)),
        capture_output=True,
        text=True,
        timeout=10,
        check=False,
    )
    assert result.returncode == 2 and result.stdout == ""
    [line] = result.stderr.splitlines()
    assert line.startswith("wormsim: ") and "world.servos.9: no servo in the place of ID 9" in line
