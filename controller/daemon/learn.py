"""Learning a gait beside the control loop, and the gaits kept in the state directory.

``wormctl learn`` trains the low-memory Actor-Critic (``learning``, factored form) over the
working segments in a worker process, so the control loop never waits for it: the onboard
kinematic model (``model`` section) is the world it learns in, failed segments resting limp.
A run has a time budget; a run over it is stopped and nothing is kept, and so is a run cancelled
(``wormctl learn cancel``, :meth:`LearnJob.cancel`). A finished run is saved
atomically in the state directory (``learning.store``: a version, the geometry, the working mask,
a checksum) as ``learned-<mask>.npz`` and becomes the gait ``learned-<mask>`` (mask: the working
segments, e.g. ``012345``).

At start the daemon loads every ``*.npz`` in the state directory that was learned for this robot
(its geometry and segment count); a file that is corrupt, of another version or for another
robot is reported in the log and in ``status`` and otherwise ignored.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import structlog

from controller.daemon.state import REST_DEG
from learning.baselines import baselines
from learning.learners import train
from learning.mdp import GaitMDP
from learning.policy import greedy_gait
from learning.runs import TrainConfig, recommended_parallel_episodes
from learning.store import MAX_FILE_BYTES, load, save_result
from learning.warm import WARM_SIGMA_INIT, follow_cycle, gait_policy, project_policy
from wormcore.gaits import Gait
from wormcore.params import PAPER_LEVELS_DEG, RobotParams

log = structlog.get_logger(__name__)

#: The paper's six-segment budget: 45,000 trials x 140 steps, alpha 0.4, gamma 0.7.
DEFAULT_TRIALS = 45_000
DEFAULT_STEPS = 140
DEFAULT_ALPHA = 0.4
DEFAULT_GAMMA = 0.7
DEFAULT_BUDGET_S = 120.0
#: How much nicer than the daemon the learning worker runs.
WORKER_NICE = 10
#: The worker reports the trials it has finished this often.
PROGRESS_INTERVAL_S = 0.5


#: The relearning budget (trials, steps per trial) per number of working segments: a few seconds
#: of learning on the robot's computer (the full benchmark budgets take 3-30 s); the result is
#: never worse than the reference gaits, see ``learn_in_worker``. ``bench/relearn.py`` measures
#: the learner's own gait on the fault scenarios' working sets against the exact optimum (3 and 4
#: working) or the faster reference gait (5).
RELEARN_BUDGETS: dict[int, tuple[int, int]] = {
    3: (3000, 40),
    4: (2000, 80),
    5: (5000, 140),
    6: (10_000, 140),
}


#: The budget when relearning starts warm (``learning.warm``: from the policy or the gait the robot
#: walked before this failure, or a reference gait when that walks faster, ``warm_tables``): the
#: learner searches around a known gait, so a fraction of the cold budget does.
#: ``bench/relearn.py``, seeds 0-4: the exact optimum on the scenarios' three- and four-segment
#: sets and 1.008-1.016 of the faster reference on the five-segment ones, in at most 4.2 s each
#: (EXPERIMENTS.md, section 5).
WARM_RELEARN_BUDGETS: dict[int, tuple[int, int]] = {
    3: (1500, 40),
    4: (1000, 80),
    5: (3000, 80),
    6: (10_000, 140),
}


#: Episodes run side by side when relearning, per number of working segments (any other count:
#: ``recommended_parallel_episodes``). Wider rounds cost fewer numpy calls per trial but update
#: each state once per step from the mean of more episodes; on the warm five-segment budget 1024
#: left the gait of segments 0, 2-5 at 0.954 of the two-motion gait in two seeds of three, 512 at
#: 1.009 in all.
RELEARN_PARALLEL: dict[int, int] = {3: 64, 4: 64, 5: 512, 6: 1024}


#: The learning rates (alpha, gamma) of a relearning run per number of working segments (the
#: paper's six-segment ones, ``DEFAULT_ALPHA`` and ``DEFAULT_GAMMA``, for any other count): up to
#: five the three- and four-segment benchmark's (``bench/learning.py``). On the scenarios'
#: working sets, seeds 0-2, cold: five segments, 5000 x 140 with 1024 side by side, at or above
#: the faster reference gait in 11 of 12 runs against 3 of 12 with 0.4 and 0.7; four segments
#: the optimum in 6 of 6 runs of 2000 x 80 against 3 of 6 runs of 4000 x 80.
RELEARN_RATES: dict[int, tuple[float, float]] = {
    3: (0.6, 0.9),
    4: (0.6, 0.9),
    5: (0.6, 0.9),
}


def relearn_parallel(working_segments: int) -> int:
    """Episodes run side by side when relearning over ``working_segments``."""
    width = RELEARN_PARALLEL.get(working_segments)
    return recommended_parallel_episodes(working_segments) if width is None else width


def relearn_budget(working_segments: int, warm: bool = False) -> tuple[int, int]:
    """(trials, steps) for relearning over ``working_segments``, starting warm or cold."""
    budgets = WARM_RELEARN_BUDGETS if warm else RELEARN_BUDGETS
    return budgets.get(working_segments, (DEFAULT_TRIALS, DEFAULT_STEPS))


@dataclass(frozen=True)
class WarmStart:
    """What the robot knew before relearning: the gait it walked and, if it was learned, the
    file of its policy (``learning.warm`` turns either into starting tables)."""

    gait_name: str
    cycle_deg: tuple[tuple[float, ...], ...]
    policy_path: str | None = None


def warm_tables(mdp: Any, warm: WarmStart) -> tuple[dict[str, Any] | None, str | None, list[str]]:
    """(initial tables, where they came from, why a source was passed over) for ``mdp``.

    The stored policy comes first; a policy that cannot be projected (another robot, a gait
    file without tables, a corrupt file) falls back to the gait, and a gait off the levels to a
    cold start. Runs in the worker.
    """
    passed_over: list[str] = []
    tables: dict[str, Any] | None = None
    source: str | None = None
    if warm.policy_path is not None:
        try:
            stored = load(warm.policy_path)
            tables = project_policy(stored.make_mdp(), stored.factored_tables(), mdp)
            source = f"policy {Path(warm.policy_path).stem}"
        except Exception as exc:  # a file that cannot serve: the gait still can
            passed_over.append(f"policy {warm.policy_path}: {exc}")
    if tables is None:
        try:
            cycle = mdp.gait_states(Gait(warm.gait_name, warm.cycle_deg))
            tables, source = gait_policy(mdp, cycle), f"gait {warm.gait_name}"
        except ValueError as exc:
            passed_over.append(f"gait {warm.gait_name}: {exc}")
    if tables is not None:
        # what the robot knew may walk slower over the segments left than a reference gait laid
        # onto them (the six-segment gait loses its tail's press when the tail fails): the
        # learner starts from the fastest

        _path, cycle = greedy_gait("actor-critic-factored", tables, mdp, 1)
        walks = mdp.cycle_speed(cycle)[0]
        best = max(baselines(mdp), key=lambda baseline: baseline.mm_per_step)
        if best.mm_per_step > walks:
            passed_over.append(
                f"{source}: walks {walks:.2f} mm/step over these segments, the "
                f"{best.name} gait {best.mm_per_step:.2f}"
            )
            tables, source = gait_policy(mdp, list(best.cycle)), f"gait {best.name}"
    return tables, source, passed_over


def mask_name(working: Sequence[int]) -> str:
    return "".join(str(k) for k in working)


def gait_name(working: Sequence[int]) -> str:
    return f"learned-{mask_name(working)}"


def _gait_of(working: Sequence[int], cycle_deg: Any) -> Gait:
    return Gait(gait_name(working), tuple(tuple(float(a) for a in row) for row in cycle_deg))


def learn_in_worker(
    params: RobotParams,
    working: tuple[int, ...],
    trials: int,
    steps: int,
    seed: int,
    out_path: str,
    keep_best: bool = False,
    progress: Callable[[int], None] | None = None,
    warm: WarmStart | None = None,
) -> dict[str, Any]:
    """Train and save (runs in the worker process); returns the gait and its speed.

    With ``keep_best`` the learned gait is compared in the model with the two reference gaits
    laid onto the working segments (``learning.baselines``), and the fastest in mm per step is
    kept: a short relearning run can then never leave the robot slower than a known gait.
    ``warm``: start from what the robot knew (``warm_tables``) with a narrow deviation.
    """
    mdp = GaitMDP(params, working, dense=False)  # only the transitions visited: quick starts
    initial, warm_source, passed_over = (None, None, []) if warm is None else warm_tables(mdp, warm)
    alpha, gamma = (
        RELEARN_RATES.get(len(working), (DEFAULT_ALPHA, DEFAULT_GAMMA))
        if keep_best
        else (DEFAULT_ALPHA, DEFAULT_GAMMA)
    )
    config = TrainConfig(
        algorithm="actor-critic-factored",
        trials=trials,
        steps=steps,
        alpha=alpha,
        gamma=gamma,
        seed=seed,
        sigma_init=None if initial is None else WARM_SIGMA_INIT,
        parallel_episodes=relearn_parallel(len(working))
        if keep_best
        else recommended_parallel_episodes(len(working)),
    )
    result = train(mdp, config, progress, initial=initial)
    per_step, per_s = mdp.cycle_speed(result.greedy_cycle)
    candidates = {"learned": (per_step, per_s, list(result.greedy_cycle))}
    if keep_best:
        for baseline in baselines(mdp):
            candidates[baseline.name] = (
                baseline.mm_per_step,
                baseline.mm_per_s,
                list(baseline.cycle),
            )
    source = max(candidates, key=lambda name: candidates[name][0])
    per_step, per_s, cycle = candidates[source]
    if source != "learned":  # the tables are kept too (online refinement starts from them),
        # walking the kept gait on its own states
        follow_cycle(mdp, result.arrays["mean"], cycle)
        result = dataclasses.replace(
            result,
            greedy_cycle=list(cycle),
            greedy_path=list(cycle),
            extra=result.extra | {"kept": source},
        )
    save_result(out_path, mdp, result)
    cycle_deg = mdp.angles_deg(cycle).reshape(-1, params.n_segments).tolist()
    return {
        "cycle_deg": cycle_deg,
        "mm_per_step": per_step,
        "mm_per_s": per_s,
        "source": source,
        "candidates_mm_per_step": {name: value[0] for name, value in candidates.items()},
        "wall_s": result.wall_s,
        "table_bytes": result.table_bytes,
        "warm_start": warm_source,
        "warm_start_passed_over": passed_over,
    }


@dataclass
class LearnJob:
    """One learning run in a worker process, watched from the event loop."""

    working: tuple[int, ...]
    trials: int
    steps: int
    budget_s: float
    warm: WarmStart | None = None
    relearning: bool = False  # a relearning run after a failure (else the learn command's)
    started_s: float = field(default_factory=time.monotonic)
    state: str = "running"  # running, done, failed, over_budget, cancelled
    message: str | None = None
    result: dict[str, Any] | None = None
    gait: Gait | None = None
    ended_s: float | None = None
    trials_done: int = 0
    # what the worker says (progress, its result) and a cancel, as run_learn_job reads them
    _messages: asyncio.Queue[tuple[str, Any]] = field(
        default_factory=asyncio.Queue, init=False, repr=False, compare=False
    )

    def cancel(self, reason: str) -> None:
        """Stop the run: its worker is killed, nothing is kept, ``state`` becomes "cancelled"
        and ``message`` ``reason`` (once :func:`run_learn_job` has seen it, at once if it waits).
        A worker's answer that came first wins: the run ends as that says."""
        if self.state == "running":
            self._messages.put_nowait(("cancelled", reason))

    def as_dict(self) -> dict[str, Any]:
        elapsed = (self.ended_s or time.monotonic()) - self.started_s
        return {
            "state": self.state,
            "relearning": self.relearning,
            "working_segments": list(self.working),
            "trials": self.trials,
            "trials_done": self.trials if self.state == "done" else self.trials_done,
            "steps": self.steps,
            "budget_s": self.budget_s,
            "elapsed_s": round(elapsed, 1),
            "message": self.message,
            "gait": None if self.gait is None else self.gait.name,
            "mm_per_step": None if self.result is None else round(self.result["mm_per_step"], 4),
            "mm_per_s": None if self.result is None else round(self.result["mm_per_s"], 1),
            "source": None if self.result is None else self.result["source"],
            "warm_start": None if self.result is None else self.result.get("warm_start"),
            "candidates_mm_per_step": None
            if self.result is None
            else {k: round(v, 2) for k, v in self.result["candidates_mm_per_step"].items()},
        }


def _worker_main(connection: Any, *args: Any) -> None:
    """The worker process: learn, send back the result or the error, exit."""
    # The control loop comes first when the cores are busy; where a seccomp filter forbids it,
    # the worker runs at the daemon's priority.
    with contextlib.suppress(OSError):
        os.nice(WORKER_NICE)
    last = [0.0]

    def progress(done: int) -> None:  # trials finished, at most twice a second
        if time.monotonic() - last[0] >= PROGRESS_INTERVAL_S:
            last[0] = time.monotonic()
            connection.send(("progress", done))

    try:
        params, working, trials, steps, seed, out_path, keep_best, warm = args
        result = learn_in_worker(
            params,
            working,
            trials,
            steps,
            seed,
            out_path,
            keep_best=keep_best,
            progress=progress,
            warm=warm,
        )
        connection.send(("ok", result))
    except BaseException as exc:  # everything goes back to the daemon as a message
        connection.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        connection.close()


async def run_learn_job(
    job: LearnJob, params: RobotParams, state_dir: Path, seed: int = 0, keep_best: bool = False
) -> LearnJob:
    """Run ``job`` in a fresh worker process within its budget; never raises.

    The process is spawned (the daemon has threads, which fork would copy half-alive); its
    answer comes back over a pipe that the event loop watches, so no thread waits for it. Over
    budget, cancelled (:meth:`LearnJob.cancel`), or when this coroutine is cancelled (the daemon
    stopping), the worker is killed and joined before this returns (or raises CancelledError).
    """
    out = state_dir / f"{gait_name(job.working)}.npz"
    loop = asyncio.get_running_loop()
    context = multiprocessing.get_context("spawn")
    receiver, sender = context.Pipe(duplex=False)
    process = context.Process(
        target=_worker_main,
        args=(
            sender,
            params,
            job.working,
            job.trials,
            job.steps,
            seed,
            str(out),
            keep_best,
            job.warm,
        ),
        name="wormd-learn",
        daemon=True,
    )
    messages = job._messages

    def readable() -> None:
        try:
            messages.put_nowait(receiver.recv())
        except (EOFError, OSError):
            loop.remove_reader(receiver.fileno())  # the worker is gone: no more wake-ups
            messages.put_nowait(("error", "the worker died"))

    try:
        os.makedirs(state_dir, exist_ok=True)  # a mkdir: not worth a thread
        process.start()
        sender.close()
        loop.add_reader(receiver.fileno(), readable)
        deadline = loop.time() + job.budget_s
        try:
            while True:
                status, payload = await asyncio.wait_for(
                    messages.get(), max(deadline - loop.time(), 0.0)
                )
                if status != "progress":
                    break
                job.trials_done = int(payload)
        finally:
            loop.remove_reader(receiver.fileno())
    except TimeoutError:
        job.ended_s = time.monotonic()
        job.state = "over_budget"
        job.message = (
            f"learning did not finish within its budget of {job.budget_s:g} s; nothing was "
            "kept (give a larger budget)"
        )
        log.warning("learn_over_budget", budget_s=job.budget_s)
        return job
    except OSError as exc:
        status, payload = "error", f"cannot start the learning worker: {exc}"
    finally:
        if process.is_alive():
            process.kill()
        if process.pid is not None:
            await loop.run_in_executor(None, process.join, 5.0)
        receiver.close()
    job.ended_s = time.monotonic()
    if status == "cancelled":
        job.state = "cancelled"
        job.message = str(payload)
        log.warning(
            "learn_cancelled",
            relearning=job.relearning,
            working=list(job.working),
            trials_done=job.trials_done,
            elapsed_s=round(job.ended_s - job.started_s, 2),
            worker_exit=process.exitcode,
        )
        return job
    if status != "ok":
        job.state = "failed"
        job.message = f"learning failed: {payload}"
        log.error("learn_failed", error=payload)
        return job
    job.result = payload
    job.gait = _gait_of(job.working, payload["cycle_deg"])
    job.state = "done"
    job.message = f"saved to {out}"
    log.info(
        "learned",
        gait=job.gait.name,
        source=payload["source"],
        warm_start=payload["warm_start"],
        warm_start_passed_over=payload["warm_start_passed_over"] or None,
        mm_per_step=round(payload["mm_per_step"], 2),
        wall_s=round(payload["wall_s"], 1),
    )
    return job


def stored_file_budget_bytes(n_segments: int) -> int:
    """The most a gait or policy file of this robot may decompress to, for the daemon to read
    it: twice the Actor-Critic's factored tables over every segment (the largest file the daemon
    writes: (2k + 1) float64 per state, 6^k states), and never under MAX_FILE_BYTES. A six-segment
    robot's files hold about 5 MB; a file that would unpack to more than this is refused before
    anything is decompressed."""
    levels = len(PAPER_LEVELS_DEG)
    tables = (2 * n_segments + 1) * int(levels**n_segments) * 8
    return int(max(MAX_FILE_BYTES, 2 * tables))


def load_stored_gaits(
    state_dir: Path, params: RobotParams
) -> tuple[dict[str, Gait], set[str], list[dict[str, str]]]:
    """The gaits in ``state_dir`` learned for this robot, the names of those among them that
    online refinement wrote (``controller.daemon.refine``), and the files that were refused."""

    gaits: dict[str, Gait] = {}
    refined: set[str] = set()
    problems: list[dict[str, str]] = []
    if not state_dir.is_dir():
        return gaits, refined, problems
    budget = stored_file_budget_bytes(params.n_segments)
    for stale in state_dir.glob(".*.npz.*.tmp"):  # a write killed before its rename
        try:
            stale.unlink(missing_ok=True)
        except OSError as exc:  # a read-only state directory: report it, start anyway
            problems.append({"file": str(stale), "error": f"stale temporary not removed: {exc}"})
            log.error("stale_temporary_not_removed", file=str(stale), error=str(exc))
        else:
            log.warning("stale_temporary_removed", file=str(stale))
    for path in sorted(state_dir.glob("*.npz")):
        try:
            stored = load(path, max_decompressed_bytes=budget)
            if tuple(stored.levels_deg) != PAPER_LEVELS_DEG or stored.rest_deg != REST_DEG:
                raise ValueError(
                    f"learned on angle levels {list(stored.levels_deg)} deg (rest "
                    f"{stored.rest_deg:g}); this daemon walks {list(PAPER_LEVELS_DEG)} (rest "
                    f"{REST_DEG:g})"
                )
            mdp = GaitMDP(params, stored.working, stored.levels_deg, stored.rest_deg)
            mismatches = stored.mismatches(mdp)
            if mismatches:
                raise ValueError("learned for another robot: " + "; ".join(mismatches))
            cycle = mdp.angles_deg(stored.greedy_cycle).reshape(-1, params.n_segments)
            gaits[path.stem] = Gait(path.stem, tuple(tuple(map(float, r)) for r in cycle))
            if "refined" in stored.extra:
                refined.add(path.stem)
        except Exception as exc:  # a bad file is reported and ignored, never fatal
            problems.append({"file": str(path), "error": str(exc)})
            log.warning("gait_file_ignored", file=str(path), error=str(exc))
    return gaits, refined, problems
