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
from typing import Any

from controller.bus.bus import Bus, BusConfig
from controller.bus.transport import SerialTransport
from controller.robot.commission.calibrate import (
    PressCalibration,
    ZeroCalibration,
    calibrate_press,
    calibrate_zero,
)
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


class SimCalibrationLine:
    """``robot`` (an in-process simulated robot on a lockstep clock: the procedures' cycle is
    its ``lockstep_s``) behind ``sim://NAME``, a bus on it and the servo map of its servos: what
    the calibration procedures run on. ``limits_deg``: the servo map's (default the
    geometry's)."""

    def __init__(
        self,
        robot: SimRobot,
        limits_deg: tuple[float, float] | None = None,
        prefix: str = "profile",
    ) -> None:
        if limits_deg is None:
            geometry = Geometry()
            limits_deg = (geometry.min_angle_deg, geometry.max_angle_deg)
        if robot.lockstep_s is None:
            raise ValueError("the calibration line needs a robot on a lockstep clock")
        self.robot = robot
        self.period_s: float = robot.lockstep_s
        self.name = f"{prefix}-{os.getpid()}-{next(_names)}"
        register_robot(self.name, robot)
        self.bus = Bus(
            SerialTransport.open(f"sim://{self.name}"), BusConfig(timeout_margin_s=0.002)
        )
        self.servo_map = ServoMap.build(
            ServoMap.default(robot.params.n_segments).ids, limits_deg=limits_deg
        )

    def close(self) -> None:
        self.bus.close()
        unregister(self.name)

    def __enter__(self) -> SimCalibrationLine:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    async def zero(self, **kwargs: Any) -> ZeroCalibration:
        """``calibrate zero`` (kwargs: calibrate_zero's)."""
        return await calibrate_zero(
            self.bus, self.servo_map, period_s=self.period_s, sleep=_no_wait, **kwargs
        )

    async def press(self, profile: Profile, **kwargs: Any) -> PressCalibration:
        """``calibrate press`` from ``profile`` (kwargs: calibrate_press's)."""
        return await calibrate_press(
            self.bus, self.servo_map, profile, period_s=self.period_s, sleep=_no_wait, **kwargs
        )

    async def calibrated(self, straighten: bool = False) -> Profile:
        """``calibrate zero`` (``straighten``: the links held straight first, as a person's
        hands do) then ``calibrate press``: the press-calibrated profile."""
        if straighten:
            self.robot.straighten()
        return (await self.press((await self.zero()).profile)).profile


def profile_of(robot: SimRobot, straighten: bool = False) -> Profile:
    """The press-calibrated profile the real procedures make of ``robot`` (see
    :class:`SimCalibrationLine`)."""
    with SimCalibrationLine(robot) as line:
        return asyncio.run(line.calibrated(straighten))


@functools.cache
def calibrated_profile(segments: int = 6, wall_width_mm: float = 250.0) -> Profile:
    """The press-calibrated profile of the default simulated robot of ``segments`` segments in a
    channel ``wall_width_mm`` wide (made once per shape in this process)."""
    params = RobotParams(n_segments=segments, course=Course(wall_width_mm=wall_width_mm))
    return profile_of(SimRobot(params, lockstep_s=PERIOD_S))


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
