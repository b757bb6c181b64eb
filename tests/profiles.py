"""Calibration profiles of simulated robots, made by the real commissioning procedures.

On a port that is not the in-process simulator, ``walk`` refuses without a press-calibrated
profile. Tests that run ``wormd`` on a ``wormsim --pty`` terminal get one with
``install_sim_profile(state_dir)``; it lives in ``bench/_profiles.py`` (the benchmarks need it
too, and they do not import from ``tests/``).
"""

from __future__ import annotations

from bench._profiles import calibrated_profile, install_sim_profile

__all__ = ["calibrated_profile", "install_sim_profile"]
