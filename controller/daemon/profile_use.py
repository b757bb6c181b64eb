"""The profile the runtime drives the servos by (``<state_dir>/profile.yaml``).

:class:`ProfileUse` reads the profile at start and whenever commissioning ends
(:meth:`~ProfileUse.load`) and puts it to use: its signs and offsets into the servo map the
loop drives by, its grip thresholds into the segments' grip sensors, its curves into the health
monitor, its grip depths into the presses' bounds. A missing or unusable profile is reported
(``status.profile.problem``, and ``walk`` refused on a real port: :meth:`~ProfileUse.refuse`),
never fatal: the config's calibration stays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import structlog

from controller.daemon.config import Config
from controller.daemon.state import LOGGER
from controller.robot.health import HealthMonitor
from controller.robot.press import PressLimits
from controller.robot.profile import Profile, ProfileError, load_profile
from controller.robot.segments import Segment, ServoMap
from controller.robot.stepper import StepExecutor
from wormcore.wire import CommandError, ErrorCode

__all__ = ["ProfileUse"]

log = structlog.get_logger(LOGGER)


class ProfileUse:
    """The profile in use (or why there is none), and what it is put into."""

    def __init__(
        self,
        config: Config,
        path: Path,
        *,
        config_map: ServoMap,
        servo_map: ServoMap,
        segments: Sequence[Segment],
        health: HealthMonitor,
        executor: StepExecutor,
        stall_current_ma: float,
    ) -> None:
        """``config_map``: the config's servos (a profile must be of them); ``servo_map``: the
        map the loop drives by (recalibrated in place); ``stall_current_ma``: the datasheet's,
        which bounds the presses without a profile."""
        self.config = config
        self.path = path
        self.config_map = config_map
        self.servo_map = servo_map
        self.segments = segments
        self.health = health
        self.executor = executor
        self.stall_current_ma = stall_current_ma
        self.profile: Profile | None = None
        self.problem: str | None = None  # why there is no usable profile

    @property
    def zero_calibrated(self) -> bool:
        return self.profile is not None and self.profile.zero_calibrated

    def load(self) -> None:
        """Read the profile and drive the servos by it: its signs and offsets, its grip
        currents, its curves, its grip depths."""
        path = self.path
        try:
            profile = load_profile(path, self.config_map.ids)
        except ProfileError as exc:
            self.profile, self.problem = None, str(exc)
            self.health.use_profile(None)
            if path.exists():
                log.error("profile_unusable", path=str(path), error=str(exc))
            self.executor.limit_presses(self.press_limits(None))
            return
        self.profile = profile
        self.health.use_profile(profile)  # None of it without a press calibration
        self.problem = (
            None
            if profile.press_calibrated
            else f"the profile at {path} has no press "
            "calibration: run `wormctl commission` then `wormctl calibrate press`"
        )
        if profile.zero_calibrated:
            self.servo_map.recalibrate(profile.signs, profile.offsets_deg)
        if profile.press_calibrated:
            for k, segment in enumerate(self.segments):
                segment.grip.threshold_ma = profile.grip_threshold_ma(k)
                segment.grip.release_ma = profile.release_ma(k)
        log.info(
            "profile",
            path=str(path),
            created_at=profile.created_at,
            zero=profile.zero_calibrated,
            press=profile.press_calibrated,
        )
        self.executor.limit_presses(self.press_limits(profile))

    def press_limits(self, profile: Profile | None) -> PressLimits:
        """How the presses are bounded: by the profile's grip depths once it has a press
        calibration; else by measured current, against the config's fraction of the datasheet's
        stall current."""
        ids = self.servo_map.ids
        fraction = self.config.grip.current_fraction_of_stall
        if profile is not None and profile.press_calibrated:
            if not math.isclose(profile.grip_fraction, fraction):
                log.warning(
                    "grip_fraction_differs",
                    profile=profile.grip_fraction,
                    config=fraction,
                    done="presses go to the profile's grip current (its thresholds were "
                    "measured there)",
                    hint="run `wormctl calibrate press` again to grip at the config's",
                )
            return PressLimits.from_profile(profile, ids)
        return PressLimits.measured(
            ids,
            self.stall_current_ma,
            fraction,
            [segment.grip.threshold_ma for segment in self.segments],
        )

    def refuse(self, cmd: str) -> None:
        """On a real port (not the in-process simulator, nor a simulator's pty) ``cmd`` needs a
        valid, press-calibrated profile: CommandError (refused, naming what to run) else."""
        simulated = self.config.bus.is_sim or self.config.sim.control_socket is not None
        if simulated or self.problem is None:
            return
        raise CommandError(ErrorCode.REFUSED, f"{cmd} refused: {self.problem}")

    def status(self) -> dict[str, Any]:
        profile = self.profile
        return {
            "path": str(self.path),
            "created_at": None if profile is None else profile.created_at,
            "zero_calibrated": profile is not None and profile.zero_calibrated,
            "press_calibrated": profile is not None and profile.press_calibrated,
            "problem": self.problem,
        }
