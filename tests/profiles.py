"""Calibration profiles of simulated robots, made by the real commissioning procedures.

On a port that is not the in-process simulator, ``walk`` refuses without a press-calibrated
profile. Tests that run ``wormd`` on a ``wormsim --pty`` terminal get one here: ``calibrate
zero`` and ``calibrate press`` run once per robot shape (on the in-process simulator, in
lockstep: seconds of simulated time, a fraction of a second of the test's) and the file is
copied into each test's state directory, as a commissioned robot carries its profile.
"""

from __future__ import annotations

import asyncio
import functools
import itertools
import os
import shutil
import tempfile
from pathlib import Path

from controller.bus.bus import Bus, BusConfig
from controller.bus.transport import SerialTransport
from controller.robot.commission.calibrate import calibrate_press, calibrate_zero
from controller.robot.profile import PROFILE_NAME, save_profile
from controller.robot.segments import ServoMap
from sim.protocol_sim import register_robot, unregister
from sim.robot import SimRobot
from wormcore.params import Course, Geometry, RobotParams

PERIOD_S = 0.02
_names = itertools.count()
_DIR = Path(tempfile.mkdtemp(prefix="wormd-profiles-"))


async def _no_wait(_seconds: float) -> None:
    await asyncio.sleep(0)


@functools.cache
def _calibrated(segments: int, wall_width_mm: float) -> Path:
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

    async def run() -> Path:
        zero = await calibrate_zero(bus, servo_map, period_s=PERIOD_S, sleep=_no_wait)
        press = await calibrate_press(
            bus, servo_map, zero.profile, period_s=PERIOD_S, sleep=_no_wait
        )
        path = _DIR / f"{segments}-{wall_width_mm:g}" / PROFILE_NAME
        path.parent.mkdir(parents=True, exist_ok=True)
        save_profile(path, press.profile)
        return path

    try:
        return asyncio.run(run())
    finally:
        bus.close()
        unregister(name)


def install_sim_profile(
    state_dir: str | os.PathLike[str], segments: int = 6, wall_width_mm: float = 250.0
) -> Path:
    """Put the profile of a simulated robot (``segments``, in a channel of ``wall_width_mm``)
    into ``state_dir``; returns its path there."""
    target = Path(state_dir) / PROFILE_NAME
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(_calibrated(segments, wall_width_mm), target)
    os.chmod(target, 0o640)
    return target
