"""The daemon's configuration: a YAML file, validated at start, every error naming its key path.

No file at all is a valid configuration: the defaults drive the in-process simulated six-segment
robot (``bus.port: sim://wormd``), so ``wormd`` with no options runs anywhere. The defaults live
in one place, the field defaults of the sections' frozen dataclasses; ``deploy/wormd-sim.yaml``
spells every key out with its default, ``deploy/wormd.yaml`` is the real robot.

Where things are:

- :mod:`wormcore.settings`: the generic validator (field specs, the
  :class:`~wormcore.settings.Section` base, the loader of type hints, key-path errors, the YAML
  loader refusing duplicate keys, line numbers), so that any component can declare its settings;
- :mod:`controller.robot.segments` (``robot``, ``grip``) and :mod:`controller.robot.health`
  (``health``): the sections of the robot's components, kept with them;
- :mod:`.sections`: the daemon's own sections (bus, loop, gait, safety, relearn,
  refine, socket, logging, model, sim);
- :mod:`.schema`: the whole (:class:`Config`), what is derived from it, and the checks that span
  sections (the loop period against the line's wire time, the port's URL as its backend judges it);
- :mod:`.loading`: loading, from a file or parsed data, and the command line's overrides.

Everything is importable from here.
"""

from controller.daemon.config.loading import config_from_mapping, load_config, with_overrides
from controller.daemon.config.schema import (
    Config,
    backend_context,
    check_config,
    config_as_dict,
    control_period_s,
    cycle_wire_time_s,
    health_read_fields,
    known_keys,
    sim_url,
)
from controller.daemon.config.sections import (
    HEALTH_FIELDS,
    PRESENT_FIELDS,
    REFINE_SIGMA_MIN_LEVELS,
    REQUIRED_READ_FIELDS,
    SIM_PORT,
    BusSection,
    GaitConfig,
    LoggingConfig,
    LoopConfig,
    ModelConfig,
    RefineConfig,
    RelearnConfig,
    SafetyConfig,
    SimConfig,
    SocketConfig,
)
from controller.robot.health import HealthConfig
from controller.robot.segments import GripConfig, RobotConfig, ServoCalibration

__all__ = [
    "HEALTH_FIELDS",
    "PRESENT_FIELDS",
    "REFINE_SIGMA_MIN_LEVELS",
    "REQUIRED_READ_FIELDS",
    "SIM_PORT",
    "BusSection",
    "Config",
    "GaitConfig",
    "GripConfig",
    "HealthConfig",
    "LoggingConfig",
    "LoopConfig",
    "ModelConfig",
    "RefineConfig",
    "RelearnConfig",
    "RobotConfig",
    "SafetyConfig",
    "ServoCalibration",
    "SimConfig",
    "SocketConfig",
    "backend_context",
    "check_config",
    "config_as_dict",
    "config_from_mapping",
    "control_period_s",
    "cycle_wire_time_s",
    "health_read_fields",
    "known_keys",
    "load_config",
    "sim_url",
    "with_overrides",
]
