"""Calibration profiles of simulated robots, made by the real commissioning procedures.

On a port that is not the in-process simulator (``sim://``) and has no simulator control socket,
``walk`` refuses without a press-calibrated profile. A bench or a test that runs ``wormd`` on a
``wormsim --pty`` terminal gets one here: ``calibrate_zero`` and ``calibrate_press``
(``controller.robot.commission.calibrate``, what ``wormctl calibrate zero`` and ``calibrate
press`` run in the daemon) run once per robot shape on the in-process simulator in lockstep
(seconds of simulated time, a fraction of a second of this process's), and the profile is
written into each state directory, as a commissioned robot carries its profile. The simulated
robot starts with its links straight, so the zero stage reads them as a person holding them
would. ``tests/profiles.py`` uses this module too (the bench does not import from ``tests/``).
"""

from __future__ import annotations

import asyncio
import functools
import itertools
import os
from pathlib import Path

from controller.bus.bus import Bus, BusConfig
from controller.bus.transport import SerialTransport
from controller.robot.commission.calibrate import calibrate_press, calibrate_zero
from controller.robot.profile import Profile, profile_path, save_profile
from controller.robot.segments import ServoMap
from sim.protocol_sim import register_robot, unregister
from sim.robot import SimRobot
from wormcore.params import Course, Geometry, RobotParams

#: The procedures' cycle on the in-process simulator (its lockstep clock: any period will do).
PERIOD_S = 0.02
_names = itertools.count()


async def _no_wait(_seconds: float) -> None:
    await asyncio.sleep(0)


@functools.cache
def calibrated_profile(segments: int = 6, wall_width_mm: float = 250.0) -> Profile:
    """The press-calibrated profile of the default simulated robot of ``segments`` segments in a
    channel ``wall_width_mm`` wide (made once per shape in this process)."""
    geometry = Geometry()
    robot = SimRobot(
        RobotParams(n_segments=segments, course=Course(wall_width_mm=wall_width_mm)),
        lockstep_s=PERIOD_S,
    )
    name = f"profile-{os.getpid()}-{next(_names)}"
    register_robot(name, robot)
    bus = Bus(SerialTransport.open(f"sim://{name}"), BusConfig(timeout_margin_s=0.002))
    servo_map = ServoMap.build(
        ServoMap.default(segments).ids,
        limits_deg=(geometry.min_angle_deg, geometry.max_angle_deg),
    )

    async def run() -> Profile:
        zero = await calibrate_zero(bus, servo_map, period_s=PERIOD_S, sleep=_no_wait)
        press = await calibrate_press(
            bus, servo_map, zero.profile, period_s=PERIOD_S, sleep=_no_wait
        )
        return press.profile

    try:
        return asyncio.run(run())
    finally:
        bus.close()
        unregister(name)


def install_sim_profile(
    state_dir: str | os.PathLike[str], segments: int = 6, wall_width_mm: float = 250.0
) -> Path:
    """Put the profile of a simulated robot (``segments``, in a channel of ``wall_width_mm``)
    into ``state_dir`` (written atomically, mode 0640, as the daemon writes it); returns its
    path there."""
    target = profile_path(state_dir)
    target.parent.mkdir(parents=True, exist_ok=True)
    save_profile(target, calibrated_profile(segments, wall_width_mm))
    return target
