"""The relearn supervisor: the gaits the robot knows, and the learning around them.

It owns the relearning runs (a worker process each, ``controller.daemon.learn``), the online
refinement of the gait walked after a resume (``controller.daemon.refine``), the saving of refined
tables to the state directory, and the records of every resume and switch (the newest
``STATUS_LOG_LIMIT`` of each, and their counts: :class:`~controller.daemon.state.BoundedLog`). The
runtime decides *when* (a segment failed; a step ended) and keeps the state machine; the
supervisor decides *what* is learned and with which budget, and tells the runtime the gait to walk.

``learn cancel`` (:meth:`RelearnSupervisor.cancel`) stops the run under way, the ``learn``
command's or a relearning run, and waits for its worker to be gone. A cancelled relearning run
ends as a failed one does: the runtime's ``finished`` sees a run without a gait and holds
(``holding``, its reason the run's message), so the robot is where a failed run leaves it.

Lockstep (``loop.clock: lockstep``): a relearning run takes ``LOCKSTEP_LEARN_S`` of the shared
clock, whatever its wall time (the robot holds for it, then the clock stands until the worker is
done, and its gait is walked no sooner). The harness's cycles then do not depend on the
machine's pace; the wall time is reported apart (``learn_wall_s``).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from controller.daemon.config import RefineConfig, RelearnConfig
from controller.daemon.learn import (
    LearnJob,
    WarmStart,
    gait_name,
    load_stored_gaits,
    relearn_budget,
    run_learn_job,
)
from controller.daemon.refine import Refiner
from controller.daemon.state import LOGGER, BoundedLog
from learning.runs import TrainConfig, TrainResult
from learning.store import load, save_result
from wormcore.gaits import Gait, regressive_wave, two_motion_gait
from wormcore.params import RobotParams

log = structlog.get_logger(LOGGER)

#: Lockstep only: a relearning run takes this long on the shared clock, whatever its wall time.
LOCKSTEP_LEARN_S = 3.0


def relearned(job: LearnJob) -> tuple[str, dict[str, Any]]:
    """What a finished relearning run kept (``learned``: its own gait; ``reference``: a
    reference gait it found faster in the model) and its figures, for the resume record: the
    learner's own gait's model speed apart from the kept one's, so a weak learner shows."""
    result = job.result or {}
    candidates = result["candidates_mm_per_step"]
    source = result["source"]
    return ("learned" if source == "learned" else "reference"), {
        "reference": None if source == "learned" else source,
        "learned_mm_per_step": round(float(candidates["learned"]), 4),
        "kept_mm_per_step": round(float(result["mm_per_step"]), 4),
        "references_mm_per_step": {
            name: round(float(value), 4) for name, value in candidates.items() if name != "learned"
        },
        "learn_wall_s": round((job.ended_s or time.monotonic()) - job.started_s, 2),
        "warm_start": result.get("warm_start"),
    }


class RelearnSupervisor:
    """The known gaits; relearning runs, refinement, saving; the resume and switch records."""

    def __init__(
        self,
        params: RobotParams,
        relearn: RelearnConfig,
        refine: RefineConfig,
        state_dir: Path,
        gaits: Mapping[str, Gait],
        *,
        lockstep: bool,
        period_s: float,
        cycle: Callable[[], int],
    ) -> None:
        """``gaits``: the built-in ones; the state directory's stored gaits join them. ``params``:
        the onboard model, which learning and refinement work in. ``cycle()``: the loop's cycle
        count (lockstep's clock)."""
        self.params = params
        self.settings = relearn
        self.refine_settings = refine
        self.state_dir = state_dir
        self._lockstep = lockstep
        self._period_s = period_s
        self._cycle = cycle
        self.gaits: dict[str, Gait] = dict(gaits)
        stored, self._refined_gaits, self.state_errors = load_stored_gaits(state_dir, params)
        self.gaits.update(stored)
        self.learn_job: LearnJob | None = None
        self._learn_task: asyncio.Task[LearnJob] | None = None
        # lockstep: the cycle from which a relearning run's gait is walked, and what does it
        self._lockstep_due: int | None = None
        self._lockstep_resume: Callable[[], None] | None = None
        self.resumes: BoundedLog[dict[str, Any]] = BoundedLog()
        self.refiner: Refiner | None = None
        self.refine_from_cycle: int | None = None  # the cycle the refiner was attached at
        self.refine_error: str | None = None
        self.refinements: BoundedLog[dict[str, Any]] = BoundedLog()
        self._refine_task: asyncio.Task[None] | None = None
        self._save_task: asyncio.Task[None] | None = None
        self._step_mark: tuple[float, float] | None = None  # (time, odometry) at a step's start

    # ------------------------------------------------------------------------- relearning

    def stored_kind(self, name: str) -> str:
        """What a known gait over the working segments is: ``refined`` (online refinement wrote
        it) or ``stored`` (learned before)."""
        return "refined" if name in self._refined_gaits else "stored"

    @property
    def learning(self) -> bool:
        """True while a learning run (relearning, or the ``learn`` command's) is running."""
        return self.learn_job is not None and self.learn_job.state == "running"

    def warm_start(self, name: str | None, gait: Gait | None) -> WarmStart | None:
        """What a relearning run starts from: the gait ``name`` walked before this failure, and
        its policy file when it was learned (None: relearn.warm_start is off, or no gait yet)."""
        if not self.settings.warm_start or gait is None or name is None:
            return None
        mask = name.removeprefix("refined-").removeprefix("learned-")
        policy = None
        if mask != name and mask.isdigit():  # a learned (or refined) gait: its tables
            path = self.state_dir / f"learned-{mask}.npz"
            policy = str(path) if path.is_file() else None  # a stat, not worth a thread
        return WarmStart(name, gait.steps, policy)

    def relearn(
        self,
        working: tuple[int, ...],
        warm: WarmStart | None,
        finished: Callable[[LearnJob], None],
    ) -> None:
        """Learn a gait over ``working``; ``finished(job)`` when it is done (in lockstep no
        sooner than ``LOCKSTEP_LEARN_S`` of the shared clock on)."""
        trials, steps = relearn_budget(len(working), warm is not None)
        trials = self.settings.trials or trials
        steps = self.settings.steps or steps

        def then(job: LearnJob) -> None:
            due = self._lockstep_due
            if job.state == "cancelled":  # at once, in lockstep too: the clock runs on
                self._lockstep_due = None
                self._lockstep_resume = None
                finished(job)
            elif self._lockstep and due is not None and self._cycle() < due:
                self._lockstep_resume = lambda: finished(job)  # at the cycle due
            else:
                finished(job)

        # lockstep: the run takes LOCKSTEP_LEARN_S of the shared clock, whatever its wall time
        self._lockstep_due = self._cycle() + math.ceil(LOCKSTEP_LEARN_S / self._period_s)
        self._lockstep_resume = None
        job = LearnJob(working, trials, steps, self.settings.budget_s, warm, relearning=True)
        self._start(job, True, then)
        log.warning(
            "relearning",
            working=list(working),
            trials=trials,
            steps=steps,
            warm_start=None if warm is None else warm.gait_name,
        )

    def learn(self, job: LearnJob) -> None:
        """The ``learn`` command's run: its gait joins the known ones; nothing is walked."""
        self._start(job, keep_best=False)

    def _start(
        self, job: LearnJob, keep_best: bool, then: Callable[[LearnJob], None] | None = None
    ) -> None:
        """Run ``job`` in its worker; its gait joins the known ones, then ``then(job)``."""
        self.learn_job = job

        def finished(task: asyncio.Task[LearnJob]) -> None:
            if task.cancelled():
                return
            if job.gait is not None:
                self.gaits[job.gait.name] = job.gait
            if then is not None:
                then(job)

        self._learn_task = asyncio.create_task(
            run_learn_job(job, self.params, self.state_dir, keep_best=keep_best), name="learn"
        )
        self._learn_task.add_done_callback(finished)

    def cancel_learning(self) -> None:
        """The runtime's own cancel (immobile, another failure, shutdown): the task is cancelled
        (its worker killed as it unwinds); nothing is told to the runtime."""
        if self._learn_task is not None and not self._learn_task.done():
            self._learn_task.cancel()
            if self.learn_job is not None:
                self.learn_job.state = "cancelled"
                self.learn_job.ended_s = time.monotonic()

    async def cancel(self, by: str) -> LearnJob | None:
        """Cancel the learning run under way for ``by`` (who asked, for the message): its worker
        is killed and waited for, nothing is kept. A relearning run then ends as a failed one
        does (the runtime holds; its reason is the run's message), at once in lockstep too.

        Returns the run (its ``state`` "cancelled", or what it ended as when its worker's
        answer came first), or None when no run was under way."""
        job, task = self.learn_job, self._learn_task
        if job is None or task is None or task.done() or not self.learning:
            return None
        if job.relearning:
            segments = ", ".join(map(str, job.working))
            reason = (
                f"relearning cancelled by {by} (a gait over segments {segments}); walk learns "
                "one again, walk GAIT walks a known gait"
            )
        else:
            reason = f"cancelled by {by}; nothing was kept"
        job.cancel(reason)
        await asyncio.wait({task})  # its done callbacks (the runtime's finished) run first
        return job

    async def lockstep_wait(self, relearning: bool) -> None:
        """Lockstep: a relearning run whose shared-clock time is up is waited for, the clock
        standing, and its gait is walked from this cycle. ``relearning``: the robot is still
        waiting for that run."""
        due = self._lockstep_due
        if due is None or self._cycle() < due:
            return
        task = self._learn_task
        if relearning and task is not None and not task.done():
            await asyncio.wait({task})  # its done callbacks (``then``) run before this wakes
        self._lockstep_due = None
        resume, self._lockstep_resume = self._lockstep_resume, None
        if resume is not None:
            resume()

    def resumed(self, record: dict[str, Any]) -> None:
        """The robot walks (or holds) on a gait again: the record for ``status``'s resumes."""
        self.resumes.append(record)
        log.warning("resumed", **record)

    # ------------------------------------------------------------------------- refinement

    @property
    def refine_task(self) -> asyncio.Task[None] | None:
        """The loading of a refiner's tables, if one is under way or was last."""
        return self._refine_task

    def start_refining(
        self,
        gait: Gait | None,
        working: tuple[int, ...],
        current: Callable[[Gait, tuple[int, ...]], bool],
    ) -> None:
        """Keep learning the resumed ``gait`` from measured steps. The tables are read from the
        gait's file in a thread; the gait is walked meanwhile, and the refiner is attached only
        if ``current(gait, working)`` still holds when they are read."""
        self.stop_refining()
        if not self.refine_settings.enabled or gait is None:
            return
        path = self.state_dir / f"{gait_name(working)}.npz"

        async def attach() -> None:
            try:
                refiner = await asyncio.to_thread(self._make_refiner, path, gait, working)
            except Exception as exc:  # no tables for this gait: it is walked as it is
                self.refine_error = f"{path.name}: {exc}"
                log.info("refine_unavailable", gait=gait.name, error=self.refine_error)
                return
            if current(gait, working):
                self.refiner = refiner
                self.refine_from_cycle = self._cycle()
                self.refine_error = None
                log.info(
                    "refining", gait=gait.name, working=list(working), cycle=self.refine_from_cycle
                )

        self._refine_task = asyncio.create_task(attach(), name="refine-load")

    def _make_refiner(self, path: Path, gait: Gait, working: tuple[int, ...]) -> Refiner:
        stored = load(path)
        tables = stored.factored_tables()
        if stored.working != working:
            raise ValueError(f"learned for segments {list(stored.working)}")
        refiner = Refiner(
            self.params,
            working,
            gait,
            tables,
            self.refine_settings,
            seed=self.resumes.total,
            references=(two_motion_gait(len(working)), regressive_wave(len(working))),
        )
        refiner.config = stored.config
        return refiner

    def stop_refining(self) -> None:
        if self._refine_task is not None and not self._refine_task.done():
            self._refine_task.cancel()
        self._refine_task = None
        self.refiner = None
        self.refine_from_cycle = None

    def next_targets(self, gait: Gait) -> tuple[float, ...] | None:
        """The next step's targets when the refiner drives ``gait`` (None: the gait's own)."""
        refiner = self.refiner
        if refiner is not None and refiner.gait is gait:
            return refiner.next_step()
        return None

    def step_started(self, now_s: float, odometry_mm: float) -> None:
        self._step_mark = (now_s, odometry_mm)

    def step_measured(
        self, now_s: float, odometry_mm: float, gait: Gait | None, cycle: int, at_s: float
    ) -> Gait | None:
        """A step of ``gait`` ended: the refiner learns from what the odometer measured over it.
        Returns the gait to walk from now on when the refiner switched (``at_s``: now, in
        seconds since start), else None."""
        refiner, mark = self.refiner, self._step_mark
        if refiner is None or mark is None or refiner.gait is not gait:
            return None
        switch = refiner.measured(odometry_mm - mark[1], now_s - mark[0])
        if switch is None:
            return None
        self.gaits[refiner.gait.name] = refiner.gait
        record = switch | {"at_s": at_s, "cycle": cycle}
        self.refinements.append(record)
        log.warning("gait_refined", **{k: v for k, v in record.items() if k != "steps_deg"})
        if self.refine_settings.save:
            self._save_task = asyncio.create_task(self._save_refined(refiner), name="refine-save")
        return refiner.gait

    async def _save_refined(self, refiner: Refiner) -> None:
        """Save the refined tables, walking the gait switched to, as the working set's gait."""
        arrays = refiner.arrays()
        cycle = list(refiner.cycle)
        path = self.state_dir / f"{gait_name(refiner.mdp.working)}.npz"
        result = TrainResult(
            config=refiner.config or TrainConfig(algorithm="actor-critic-factored"),
            arrays=arrays,
            trial_rewards=np.zeros(0),
            greedy_cycle=cycle,
            greedy_path=cycle,
            wall_s=0.0,
            table_bytes=int(sum(a.nbytes for a in arrays.values())),
            extra={"refined": refiner.switches[-1]},
        )
        try:
            await asyncio.to_thread(save_result, path, refiner.mdp, result)
            log.info("refined_gait_saved", file=str(path))
        except OSError as exc:
            log.error("refined_gait_not_saved", file=str(path), error=str(exc))

    async def shutdown(self) -> None:
        """Refinement stops, a refined gait being saved is finished, a learning run is killed
        (nothing half-written is kept)."""
        self.stop_refining()
        if self._save_task is not None and not self._save_task.done():
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._save_task, 10.0)
        if self._learn_task is not None and not self._learn_task.done():
            self._learn_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._learn_task
