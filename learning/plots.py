"""PNG figures of a training run, as in the paper (matplotlib, an optional extra).

* ``plot_rewards``: the summed reward of every trial, with its running mean (Figures 7 and 8).
* ``plot_angles``: each segment's angle over the steps of the greedy episode, one panel per
  segment, head at the top (Figures 9, 10 and 12); failed segments are drawn grey and dashed.

matplotlib is imported only here and only when a figure is drawn, with the non-interactive Agg
backend (no display needed). Without it, ``MatplotlibMissingError`` says how to install it.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from wormcore.errors import WormdError

INSTALL_HINT = "matplotlib is not installed: pip install 'wormd[plot]'"


class MatplotlibMissingError(WormdError):
    """Drawing was asked for, but matplotlib (the ``plot`` extra) is not installed."""


def _pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend, or ``MatplotlibMissingError``."""
    try:
        matplotlib = importlib.import_module("matplotlib")
    except ImportError as exc:
        raise MatplotlibMissingError(INSTALL_HINT) from exc
    matplotlib.use("Agg")
    return importlib.import_module("matplotlib.pyplot")


def running_mean(values: npt.ArrayLike, window: int) -> npt.NDArray[np.float64]:
    """Mean of the last ``window`` values at each position (fewer at the start)."""
    x = np.asarray(values, dtype=np.float64)
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    sums = np.cumsum(np.concatenate(([0.0], x)))
    ends = np.arange(1, len(x) + 1)
    starts = np.maximum(0, ends - window)
    result: npt.NDArray[np.float64] = (sums[ends] - sums[starts]) / (ends - starts)
    return result


def plot_rewards(trial_rewards: npt.ArrayLike, path: Path, title: str) -> Path:
    """Draw the summed reward per trial (and a running mean) to the PNG ``path``."""
    rewards = np.asarray(trial_rewards, dtype=np.float64)
    if rewards.size == 0:
        raise ValueError("there are no trial rewards to plot")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5), layout="constrained")
    try:
        trials = np.arange(1, rewards.size + 1)
        ax.plot(trials, rewards, lw=0.6, alpha=0.5, label="summed reward of the trial")
        window = max(1, rewards.size // 50)
        if window > 1:
            ax.plot(
                trials,
                running_mean(rewards, window),
                lw=1.8,
                label=f"running mean of {window} trials",
            )
        ax.set_xlabel("trial")
        ax.set_ylabel("summed reward")
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right")
        fig.savefig(path, dpi=120)
    finally:
        plt.close(fig)
    return path


def plot_angles(
    angles_deg: npt.ArrayLike, working_mask: tuple[bool, ...], path: Path, title: str
) -> Path:
    """Draw each segment's angle over the steps (rows of ``angles_deg``) to the PNG ``path``."""
    angles = np.asarray(angles_deg, dtype=np.float64)
    if angles.ndim != 2 or angles.shape[0] == 0 or angles.shape[1] != len(working_mask):
        raise ValueError(f"expected (steps, {len(working_mask)}) angles, got shape {angles.shape}")
    plt = _pyplot()
    n_steps, n_segments = angles.shape
    fig, axes = plt.subplots(
        n_segments,
        1,
        sharex=True,
        squeeze=False,
        figsize=(8, 1.1 * n_segments + 1.2),
        layout="constrained",
    )
    try:
        steps = np.arange(n_steps)
        for row, segment in enumerate(reversed(range(n_segments))):  # the head on top
            ax = axes[row][0]
            working = working_mask[segment]
            ax.step(
                steps,
                angles[:, segment],
                where="post",
                color="C0" if working else "0.6",
                ls="-" if working else "--",
            )
            ax.set_ylim(-10, 115)
            ax.set_yticks([0, 50, 100])
            role = {0: " tail", n_segments - 1: " head"}.get(segment, "")
            label = f"seg {segment}{role}" + ("" if working else "\n(failed)")
            ax.set_ylabel(label, rotation=0, ha="right", va="center")
            ax.grid(True, alpha=0.3)
        axes[-1][0].set_xlabel("step")
        fig.suptitle(title)
        fig.savefig(path, dpi=120)
    finally:
        plt.close(fig)
    return path
