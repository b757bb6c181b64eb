"""The daemon's own config sections: bus (as the daemon drives it), loop, gait, safety,
relearn, refine, socket, logging, model and sim.

The sections of the robot's components live with them: ``robot`` and ``grip`` in
:mod:`controller.robot.segments`, ``health`` in :mod:`controller.robot.health`. All derive from
:class:`wormcore.settings.Section`, which checks ranges from each field's ``metadata``.
"""

from __future__ import annotations

import difflib
import grp
from dataclasses import dataclass, field
from typing import Final, Literal

from controller.bus.bus import BusConfig
from wormcore import protocol as proto
from wormcore.params import Course
from wormcore.settings import KeyPathError, Section, show, spec
from wormcore.wire import MAX_SOCKET_PATH_BYTES

__all__ = [
    "HEALTH_FIELDS",
    "PRESENT_FIELDS",
    "REFINE_SIGMA_MIN_LEVELS",
    "REQUIRED_READ_FIELDS",
    "SIM_PORT",
    "BusSection",
    "GaitConfig",
    "LoggingConfig",
    "LoopConfig",
    "ModelConfig",
    "RefineConfig",
    "RelearnConfig",
    "SafetyConfig",
    "SimConfig",
    "SocketConfig",
]

#: The port ``--sim`` selects: the in-process simulator.
SIM_PORT: Final = "sim://wormd"
#: Registers of the present block (Flags 0x09, addresses 42..59): what a control cycle can read.
PRESENT_FIELDS: Final[tuple[str, ...]] = tuple(
    reg.name
    for reg in proto.REGISTERS
    if proto.REPLY_BLOCKS[proto.ReplySelect.PRESENT][0] <= reg.address
    and reg.end <= sum(proto.REPLY_BLOCKS[proto.ReplySelect.PRESENT])
)
#: What the loop cannot do without: health needs the position, grip sensing the current.
REQUIRED_READ_FIELDS: Final = ("present_position", "present_current")
#: What the loop reads from one servo every ``loop.full_read_every`` cycles, in place of its
#: read_fields: temperature and voltage too (one contiguous span, Flags 0x0F).
HEALTH_FIELDS: Final = ("present_temperature", "present_voltage")
#: The online refinement's exploring deviation never falls below this many angle levels.
REFINE_SIGMA_MIN_LEVELS = 0.3


@dataclass(frozen=True)
class BusSection(Section):
    """The RS485 line (the ``bus`` section); :meth:`bus_config` is what the bus takes.

    A lost port (the USB adapter unplugged, the tty answering EIO: an error of the port itself,
    not a servo that does not answer) does not end the daemon: the loop stops sending, the servos
    hold their last goals with torque on, walking pauses (``holding``) and the port is reopened
    every ``reconnect_interval_s``, in a worker thread, while the loop keeps its period and the
    watchdog is pinged. Once it opens, the servos are taken over as at start (torque on, read
    whole, goals = the angles read). ``lost_exit_s`` > 0 gives up after that long lost: exit
    status 1, and systemd restarts wormd.
    """

    port: str = field(
        default=SIM_PORT,
        metadata=spec(
            "a device path (/dev/ttyUSB0) or a pyserial URL; sim://NAME is the in-process "
            "simulator",
            nonempty=True,
            expected="a device path such as /dev/ttyUSB0 or a URL such as sim://wormd",
        ),
    )
    baud: int = field(
        default=115200,
        metadata=spec(
            "line speed; the servos' baud rate register must agree",
            choices=tuple(sorted(proto.BAUD_RATE_CODES.values())),
        ),
    )
    return_delay_s: float = field(
        default=100e-6, metadata=spec("the servos' reply delay (register 0x07)", low=0.0)
    )
    timeout_margin_s: float = field(
        default=0.005,
        metadata=spec("adapter and scheduling latency on top of the wire time", low=0.0),
    )
    retries: int = field(
        default=2, metadata=spec("extra attempts after a failed transaction", low=0, high=10)
    )
    echo: bool = field(
        default=False, metadata=spec("the adapter hears its own transmission (one-wire)")
    )
    plausibility_check: bool = field(
        default=True, metadata=spec("treat impossible register values as a corrupted reply")
    )
    rs485: bool = field(
        default=False,
        metadata=spec("kernel RS485 mode (TIOCSRS485) for adapters that need it"),
    )
    low_latency: bool = field(
        default=True, metadata=spec("ASYNC_LOW_LATENCY on the tty (no 16 ms FTDI latency)")
    )
    reconnect_interval_s: float = field(
        default=1.0,
        metadata=spec(
            "while the port is lost (adapter unplugged, EIO) the robot holds its last goals and "
            "the port is reopened this often",
            low=0.05,
            high=60.0,
        ),
    )
    lost_exit_s: float = field(
        default=0.0,
        metadata=spec(
            "after the port has been lost this long, wormd exits with status 1 (so that "
            "systemd restarts it); 0: retry for ever",
            low=0.0,
        ),
    )

    def _check(self) -> None:
        try:
            self.bus_config()
        except ValueError as exc:
            raise KeyPathError((), str(exc)) from None
        if 0 < self.lost_exit_s < self.reconnect_interval_s:
            raise KeyPathError(
                ("lost_exit_s",),
                f"{self.lost_exit_s:g} s gives up before the first reconnection attempt "
                f"(bus.reconnect_interval_s is {self.reconnect_interval_s:g} s); make it 0 "
                f"(retry for ever) or at least {self.reconnect_interval_s:g}",
            )

    def bus_config(self) -> BusConfig:
        """The line parameters :class:`~controller.bus.bus.Bus` takes."""
        return BusConfig(
            baud=self.baud,
            return_delay_s=self.return_delay_s,
            timeout_margin_s=self.timeout_margin_s,
            retries=self.retries,
            echo=self.echo,
            plausibility_check=self.plausibility_check,
        )

    @property
    def is_sim(self) -> bool:
        """True when the port is the in-process simulator (``sim://NAME``)."""
        return self.port.startswith("sim://")


@dataclass(frozen=True)
class LoopConfig(Section):
    """The fixed-rate control loop."""

    period_s: float | None = field(
        default=None,
        metadata=spec(
            "control period; null: the read plan's wire time x (1 + period_margin), at least "
            "min_period_s",
            low=0.0,
            low_open=True,
        ),
    )
    period_margin: float = field(
        default=0.1, metadata=spec("slack on the wire time of a cycle", low=0.0)
    )
    min_period_s: float = field(
        default=0.01,
        metadata=spec("shortest computed period", low=0.0, low_open=True),
    )
    read_fields: tuple[str, ...] = field(
        default=REQUIRED_READ_FIELDS,
        metadata=spec("registers of the present block read from every servo each cycle"),
    )
    full_read_every: int = field(
        default=10,
        metadata=spec(
            "every Nth cycle one servo (round robin) gets the whole present block; 0 disables",
            low=0,
        ),
    )
    summary_interval_s: float = field(
        default=1.0,
        metadata=spec("one log summary line per this many seconds", low=0.0, low_open=True),
    )
    clock: Literal["real", "lockstep"] = field(
        default="real",
        metadata=spec(
            "real: a cycle every period_s of wall time; lockstep: cycles back to back, time is "
            "cycles x period_s, shared with a simulator run with wormsim --lockstep (tests); "
            "in lockstep the clock stands after the first cycle until a command other than "
            "status, gaits or fault"
        ),
    )

    def _check(self) -> None:
        if not self.read_fields:
            raise KeyPathError(
                ("read_fields",),
                f"expected a list of present-block registers, at least "
                f"{', '.join(REQUIRED_READ_FIELDS)}; got an empty list",
            )
        for index, name in enumerate(self.read_fields):
            if name not in PRESENT_FIELDS:
                close = difflib.get_close_matches(str(name), PRESENT_FIELDS, n=1)
                hint = f" (did you mean {close[0]}?)" if close else ""
                raise KeyPathError(
                    ("read_fields", index),
                    f"{show(name)} is not a register of the present block{hint}; "
                    f"known: {', '.join(PRESENT_FIELDS)}",
                )
            if name in self.read_fields[:index]:
                raise KeyPathError(("read_fields", index), f"{name} is listed twice")
        missing = [name for name in REQUIRED_READ_FIELDS if name not in self.read_fields]
        if missing:
            raise KeyPathError(
                ("read_fields",),
                f"must include {', '.join(missing)} (health needs the position, grip sensing "
                f"the current), got {show(self.read_fields)}",
            )

    def period_for(self, wire_time_s: float) -> float:
        """The control period for a cycle whose line time is ``wire_time_s``."""
        if self.period_s is not None:
            return self.period_s
        return max(self.min_period_s, wire_time_s * (1.0 + self.period_margin))


@dataclass(frozen=True)
class GaitConfig(Section):
    """Gait execution."""

    default: str = field(
        default="two-motion", metadata=spec("the gait walk uses unless told", nonempty=True)
    )
    step_timeout_s: float = field(
        default=2.0,
        metadata=spec("longest a step may take before it counts as failed", low=0.0, low_open=True),
    )
    arrive_tolerance_deg: float = field(
        default=2.0,
        metadata=spec(
            "a segment has arrived within this of its goal angle",
            low=0.0,
            low_open=True,
            high=90.0,
        ),
    )


@dataclass(frozen=True)
class SafetyConfig(Section):
    """What the robot is left doing when things stop."""

    on_shutdown: Literal["hold", "relax"] = field(
        default="hold", metadata=spec("what SIGTERM leaves the robot doing")
    )
    failed_segment: Literal["torque_off", "brake"] = field(
        default="torque_off", metadata=spec("the passive state of a failed segment's servos")
    )


@dataclass(frozen=True)
class RelearnConfig(Section):
    """Relearning a gait when a segment fails (``controller.daemon.learn``)."""

    enabled: bool = field(default=True, metadata=spec("relearn and walk on after a failure"))
    budget_s: float = field(
        default=60.0,
        metadata=spec("longest a relearning run may take", low=0.0, low_open=True),
    )
    trials: int | None = field(
        default=None,
        metadata=spec("trials of a relearning run; null: by the number of working segments", low=1),
    )
    steps: int | None = field(
        default=None,
        metadata=spec("steps per trial; null: by the number of working segments", low=1),
    )
    warm_start: bool = field(
        default=True,
        metadata=spec(
            "start from the policy or gait walked before the failure (else from nothing)"
        ),
    )


@dataclass(frozen=True)
class RefineConfig(Section):
    """Online refinement of a learned gait from measured steps (``controller.daemon.refine``)."""

    enabled: bool = field(
        default=True, metadata=spec("keep learning from measured progress while walking")
    )
    explore_every_steps: int = field(
        default=12, metadata=spec("gait steps between two exploring excursions", low=1)
    )
    explore_steps: int = field(
        default=2, metadata=spec("exploring steps per excursion; 0: never explore", low=0)
    )
    sigma_levels: float = field(
        default=0.6,
        metadata=spec(
            "deviation of the exploring samples, in angle levels", low=REFINE_SIGMA_MIN_LEVELS
        ),
    )
    trial_steps: int = field(
        default=8,
        metadata=spec("steps a candidate gait is walked (and the walking gait measured)", low=2),
    )
    switch_margin: float = field(
        default=0.05,
        metadata=spec("a candidate must be this fraction faster (mm/s) to be kept", low=0.0),
    )
    save: bool = field(
        default=True, metadata=spec("save a gait switched to in the state directory")
    )


@dataclass(frozen=True)
class SocketConfig(Section):
    """The Unix socket of the JSON-lines API.

    Who may connect is the socket file's business (``mode``, and the group it is created with);
    what a connection may send is its role's (``operator_group``, ``observer_group``; see
    ``controller.daemon.server``): with both null, as before roles existed, whoever can connect
    may send every command. The groups must exist on the machine the daemon starts on; that is
    checked when the config is loaded, so a typo stops the daemon at start with one line, not
    later with every command refused.
    """

    path: str | None = field(
        default=None,
        metadata=spec("socket path; null: the daemon's default", nonempty=True),
    )
    mode: int = field(
        default=0o660,
        metadata=spec(
            "permissions of the socket file (octal)",
            low=0,
            high=0o777,
            octal=True,
            expected="a file mode such as 0660 (octal, at most 0777)",
        ),
    )
    max_clients: int = field(default=64, metadata=spec("connections served at once", low=1))
    max_clients_per_uid: int = field(
        default=16,
        metadata=spec("connections one user may hold (an estop always gets through)", low=1),
    )
    idle_timeout_s: float = field(
        default=60.0,
        metadata=spec(
            "a client that is not watching and sends no complete line for this long is "
            "disconnected",
            low=0.0,
            low_open=True,
        ),
    )
    watch_queue_lines: int = field(
        default=256,
        metadata=spec("a watcher that falls this many lines behind is dropped", low=1),
    )
    telemetry_hz: float = field(
        default=10.0,
        metadata=spec("telemetry lines per second to watchers", low=0.0, low_open=True),
    )
    operator_group: str | None = field(
        default=None,
        metadata=spec(
            "group whose members (and root, and the daemon's own user) may send every command; "
            "anyone else who can open the socket may send only estop, or what observer_group "
            "allows; null: whoever can open the socket may send every command",
            nonempty=True,
            expected="the name of an existing group, such as wormd",
        ),
    )
    observer_group: str | None = field(
        default=None,
        metadata=spec(
            "group whose members may only look and stop: status, watch, gaits and estop "
            "(needs operator_group); null: no observers",
            nonempty=True,
            expected="the name of an existing group, such as wormd-observe",
        ),
    )

    def _check(self) -> None:
        if self.path is not None:
            size = len(self.path.encode("utf-8", "surrogateescape"))
            if size > MAX_SOCKET_PATH_BYTES:
                raise KeyPathError(
                    ("path",),
                    f"a Unix socket path has at most {MAX_SOCKET_PATH_BYTES} bytes, "
                    f"got {size}: {show(self.path)}",
                )
        self._check_groups()

    def _check_groups(self) -> None:
        """The role groups exist, and the observer group means something (without an operator
        group everyone is an operator; a group cannot be both)."""
        for key in ("operator_group", "observer_group"):
            name = getattr(self, key)
            if name is None:
                continue
            try:
                grp.getgrnam(name)
            except (KeyError, ValueError):  # ValueError: a NUL in the name
                raise KeyPathError(
                    (key,),
                    f"there is no group {show(name)} on this machine; create it "
                    f"(groupadd {name}) or fix the name, or set null",
                ) from None
        if self.observer_group is None:
            return
        if self.operator_group is None:
            raise KeyPathError(
                ("observer_group",),
                f"{show(self.observer_group)} has no effect without socket.operator_group "
                f"(without it every client may send every command); set operator_group too, "
                f"or set observer_group null",
            )
        if self.observer_group == self.operator_group:
            raise KeyPathError(
                ("observer_group",),
                f"{show(self.observer_group)} is the operator_group too; a group is either the "
                f"operator or the observer group, not both",
            )


@dataclass(frozen=True)
class LoggingConfig(Section):
    """Logging (structlog)."""

    level: Literal["debug", "info", "warning", "error"] = field(
        default="info", metadata=spec("least severe level logged")
    )
    format: Literal["auto", "json", "console"] = field(
        default="auto",
        metadata=spec("auto: console on a terminal, JSON otherwise (e.g. under systemd)"),
    )


@dataclass(frozen=True)
class ModelConfig(Section):
    """The onboard kinematic model: the course the gaits are made for and learned in.

    The gait executor presses a gripping segment as far beyond the wall it finds as the gait's
    angle lies beyond this course's contact angle; odometry starts from it too.
    """

    course: Course = field(
        default_factory=Course,
        metadata=spec("the nominal running course (see wormcore.params.Course)"),
    )


@dataclass(frozen=True)
class SimConfig(Section):
    """The simulator: the in-process one (``course``, ``seed``, ``wire_time``, ``faults``,
    ``world``: used only when ``bus.port`` is ``sim://...``), or the control socket of a separate
    one (``control_socket``: a ``wormsim --pty --control PATH`` on ``bus.port``'s terminal),
    through which the ``fault`` command injects, at a time or at a gait step (see
    ``sim.control``)."""

    course: Course = field(
        default_factory=Course, metadata=spec("the simulated running course (see wormcore.params)")
    )
    seed: int = field(default=0, metadata=spec("seed of every random fault effect", low=0))
    wire_time: bool = field(
        default=True,
        metadata=spec("replies take their real wire time (bytes x 10 / baud + return delay)"),
    )
    faults: str | None = field(
        default=None,
        metadata=spec(
            "a YAML fault scenario (sim.faults); a relative path is relative to the config file",
            nonempty=True,
        ),
    )
    world: str | None = field(
        default=None,
        metadata=spec(
            "a YAML world (sim.world: how the simulated servos differ from the onboard model); "
            "a relative path is relative to the config file",
            nonempty=True,
        ),
    )
    control_socket: str | None = field(
        default=None,
        metadata=spec(
            "the control socket of a wormsim --pty --control PATH on bus.port (fault injection)",
            nonempty=True,
        ),
    )
