"""``wormlearn``: offline learning and evaluation of gaits.

    wormlearn train    [ROBOT] [--algorithm A] [--trials N] [--steps N] [--alpha X] [--gamma X]
                       [--seed S] [--objective O] [--parallel B] [--temperature T]
                       [--memory-budget SIZE] [--out FILE] [--json]
    wormlearn eval     FILE [--segments N] [--working LIST] [--json]
    wormlearn optimum  [ROBOT] [--objective O] [--method howard|karp] [--json]
    wormlearn compare  [ROBOT] [--policy FILE ...] [--method howard|karp] [--json]
    wormlearn plot     FILE [--out-dir DIR] [--json]

ROBOT is ``--segments N`` (default 6) and ``--working LIST`` (comma-separated segment indices,
tail = 0; default all), plus ``--workers N`` (processes computing the outcome tables). At least
three segments must work: peristalsis needs three.

* ``train`` learns a gait (``learning.learners.train``; Q-learning through ``learning.qlearning``,
  which owns the memory budget), shows a progress bar on a terminal (none when stderr is piped)
  and prints the greedy gait as angle vectors, its mm/step and mm/s and the wall time; ``--out``
  saves the policy and its learning curve (``learning.store``).
* ``eval`` evaluates a saved policy's greedy gait, after checking, if ``--segments`` or
  ``--working`` is given, that it was learned for that robot.
* ``optimum`` gives the exact best cycle (at most 4 working segments).
* ``compare`` tabulates the optimum (k <= 4), the two-motion gait, the regressive wave and the
  policies given, in mm/step, mm/s and as fractions of the optimum.
* ``plot`` draws the summed reward per trial and each segment's angle over the greedy episode
  into PNG files (needs matplotlib: ``pip install 'wormd[plot]'``).

With ``--json`` the result is one JSON object on one line of stdout. A bad argument, a missing
or unreadable file or a refused computation is one line ``wormlearn: ...`` on stderr and exit
status 2; Ctrl-C exits with 130.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import re
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from tqdm import tqdm  # type: ignore[import-untyped, unused-ignore]

from learning.baselines import Baseline, baselines
from learning.mdp import GaitMDP
from learning.optimum import MAX_OPTIMUM_SEGMENTS, METHODS, CycleResult, optimum
from learning.policy import greedy_gait
from learning.qlearning import (
    DEFAULT_MEMORY_BUDGET_BYTES,
    PAPER_ALPHA,
    PAPER_GAMMA,
    check_memory_budget,
    format_bytes,
    train_q,
)
from learning.runs import (
    ALGORITHMS,
    OBJECTIVES,
    Progress,
    TrainConfig,
    TrainResult,
    recommended_parallel_episodes,
)
from learning.store import StoredPolicy, load, save_result
from wormcore.batch import shutdown_workers
from wormcore.cliutil import EXIT_USAGE, OneLineParser, integer, positive_int
from wormcore.errors import WormdError
from wormcore.layout import MIN_WORKING_SEGMENTS
from wormcore.params import RobotParams

PROG = "wormlearn"
EXIT_INTERRUPTED = 130
DEFAULT_SEGMENTS = 6
UNITS = {"mm_per_step": "mm/step", "mm_per_s": "mm/s"}

#: The shared learner interface (``learning.runs``).
Learner = Callable[[GaitMDP, TrainConfig, Progress | None], TrainResult]

_SIZE = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:e[+-]?[0-9]+)?)\s*([kmgt]?)(i?)(b?)\s*$", re.I)
_SIZE_POWERS = {"": 0, "k": 1, "m": 2, "g": 3, "t": 4}


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def _working_list(text: str) -> tuple[int, ...]:
    try:
        indices = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated segment indices such as 0,1,3,4,5, got {text!r}"
        ) from None
    return indices


def parse_size(text: str) -> int:
    """Bytes of a size such as ``1073741824``, ``512MB`` (10^6), ``1GiB`` or ``1G`` (2^30)."""
    match = _SIZE.match(text)
    if match is None:
        raise ValueError(f"expected a size such as 1GiB, 500MB or 1073741824, got {text!r}")
    number, prefix, binary, _b = match.groups()
    power = _SIZE_POWERS[prefix.lower()]
    if binary and not prefix:
        raise ValueError(f"expected a size such as 1GiB, 500MB or 1073741824, got {text!r}")
    # A bare prefix (1G) is binary, as in most system tools; kB/MB/GB are decimal.
    base = 1024 if binary or not _b else 1000
    return int(float(number) * base**power)


def _size(text: str) -> int:
    try:
        return parse_size(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# ----------------------------------------------------------------------------------- the parser


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog=PROG, description="Learn, evaluate and compare gaits offline.")
    parser.add_version()
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    commands.required = True

    def robot_options(sub: argparse.ArgumentParser, default_segments: int | None) -> None:
        default = "the file's" if default_segments is None else str(default_segments)
        sub.add_argument(
            "--segments",
            type=positive_int,
            default=default_segments,
            help=f"number of segments (default {default})",
        )
        sub.add_argument(
            "--working",
            type=_working_list,
            metavar="LIST",
            help="working segments, comma-separated, tail = 0 (default all)",
        )

    def output_options(sub: argparse.ArgumentParser) -> None:
        sub.add_argument("--json", action="store_true", help="print one JSON object")

    def workers_option(sub: argparse.ArgumentParser) -> None:
        sub.add_argument(
            "--workers",
            type=positive_int,
            default=1,
            help="processes computing the outcome tables (default 1)",
        )

    train = commands.add_parser("train", help="learn a gait")
    robot_options(train, DEFAULT_SEGMENTS)
    workers_option(train)
    train.add_argument(
        "--algorithm",
        choices=ALGORITHMS,
        default="actor-critic-factored",
        help="learner (default actor-critic-factored; actor-critic is the paper's joint form)",
    )
    train.add_argument(
        "--trials",
        type=positive_int,
        default=TrainConfig.trials,
        help=f"trials (episodes) (default {TrainConfig.trials})",
    )
    train.add_argument(
        "--steps",
        type=positive_int,
        default=TrainConfig.steps,
        help=f"steps per trial (default {TrainConfig.steps})",
    )
    train.add_argument(
        "--alpha",
        type=_float,
        help=f"learning rate (default {TrainConfig.alpha}, Q-learning {PAPER_ALPHA})",
    )
    train.add_argument(
        "--gamma",
        type=_float,
        help=f"discount (default {TrainConfig.gamma}, Q-learning {PAPER_GAMMA})",
    )
    train.add_argument("--seed", type=integer, default=0, help="random seed (default 0)")
    train.add_argument(
        "--objective",
        choices=OBJECTIVES,
        default="mm_per_step",
        help="what the reward pays for (default mm_per_step)",
    )
    train.add_argument(
        "--parallel",
        type=positive_int,
        metavar="B",
        help="episodes run in lockstep (default 8 for up to 4 working segments, 1024 beyond; "
        "1 is the paper's sequential trials, Q-learning's default)",
    )
    train.add_argument(
        "--temperature",
        type=_float,
        default=TrainConfig.temperature,
        help=f"Boltzmann temperature of Q-learning (default {TrainConfig.temperature})",
    )
    train.add_argument(
        "--memory-budget",
        type=_size,
        default=DEFAULT_MEMORY_BUDGET_BYTES,
        metavar="SIZE",
        help="largest Q-table allowed (default 1GiB)",
    )
    train.add_argument("--out", type=Path, metavar="FILE", help="save the policy (.npz)")
    output_options(train)

    evaluate = commands.add_parser("eval", help="evaluate a saved policy's greedy gait")
    evaluate.add_argument("file", type=Path, metavar="FILE")
    robot_options(evaluate, None)
    output_options(evaluate)

    best = commands.add_parser("optimum", help="the exact best cyclic gait (k <= 4)")
    robot_options(best, DEFAULT_SEGMENTS)
    workers_option(best)
    best.add_argument(
        "--objective",
        choices=OBJECTIVES,
        default="mm_per_step",
        help="what to maximise (default mm_per_step)",
    )
    best.add_argument(
        "--method",
        choices=METHODS,
        default="howard",
        help="maximum-mean-cycle algorithm (default howard)",
    )
    output_options(best)

    compare = commands.add_parser("compare", help="optimum, reference gaits and policies")
    robot_options(compare, DEFAULT_SEGMENTS)
    workers_option(compare)
    compare.add_argument(
        "--policy",
        type=Path,
        action="append",
        default=[],
        metavar="FILE",
        help="a saved policy to include (repeatable)",
    )
    compare.add_argument(
        "--method",
        choices=METHODS,
        default="howard",
        help="maximum-mean-cycle algorithm (default howard)",
    )
    output_options(compare)

    plot = commands.add_parser("plot", help="draw a saved training run (PNG)")
    plot.add_argument("file", type=Path, metavar="FILE")
    plot.add_argument(
        "--out-dir",
        type=Path,
        default=Path("."),
        metavar="DIR",
        help="directory for the PNG files (default .)",
    )
    output_options(plot)
    return parser


# ----------------------------------------------------------------------------------- helpers


def make_mdp(segments: int, working: Sequence[int] | None, workers: int = 1) -> GaitMDP:
    """The MDP of a default robot of ``segments`` segments with ``working`` working."""
    indices = tuple(range(segments)) if working is None else tuple(working)
    bad = [i for i in indices if not 0 <= i < segments]
    if bad:
        raise ValueError(
            f"working segment {bad[0]} is out of range: a {segments}-segment robot has segments "
            f"0..{segments - 1}"
        )
    if len(set(indices)) != len(indices):
        raise ValueError(f"working segments must be distinct, got {','.join(map(str, indices))}")
    if len(indices) < MIN_WORKING_SEGMENTS:
        raise ValueError(
            f"{len(indices)} working segment{'s' if len(indices) != 1 else ''}: peristalsis needs "
            f"at least {MIN_WORKING_SEGMENTS}"
        )
    return GaitMDP(RobotParams(n_segments=segments), indices, workers=workers)


def _gait_rows(mdp: GaitMDP, cycle: Sequence[int]) -> list[list[float]]:
    return [list(mdp.describe_state(s)) for s in cycle]


def _format_gait(mdp: GaitMDP, cycle: Sequence[int], indent: str = "  ") -> str:
    header = " ".join(f"{'seg' + str(i):>6}" for i in range(mdp.params.n_segments))
    lines = [f"{indent}{'step':>4} {header}"]
    for step, row in enumerate(_gait_rows(mdp, cycle), 1):
        cells = " ".join(
            f"{x:6.0f}" if mdp.working_mask[i] else f"{'-':>6}" for i, x in enumerate(row)
        )
        lines.append(f"{indent}{step:>4} {cells}")
    return "\n".join(lines)


def _robot_line(mdp: GaitMDP) -> str:
    working = ",".join(map(str, mdp.working))
    return f"{mdp.params.n_segments} segments, working {working}"


def _emit(args: argparse.Namespace, payload: dict[str, Any], text: str) -> None:
    if args.json:
        print(json.dumps(payload))
    else:
        print(text)


@contextmanager
def progress_bar(total: int, label: str) -> Iterator[Progress | None]:
    """A tqdm bar on stderr while it is a terminal; ``None`` (no bar) otherwise."""
    if not sys.stderr.isatty():
        yield None
        return
    # Imported here: only a terminal shows a bar. tqdm ships no type hints.

    with tqdm(total=total, desc=label, unit="trial", file=sys.stderr) as bar:

        def update(done: int) -> None:
            bar.update(done - bar.n)

        yield update


def _speed_text(per_step: float, per_s: float) -> str:
    return f"{per_step:.2f} mm/step, {per_s:.1f} mm/s"


# ----------------------------------------------------------------------------------- train


def run_training(
    mdp: GaitMDP, config: TrainConfig, progress: Progress | None, memory_budget_bytes: int
) -> TrainResult:
    """Train with the learner of ``config.algorithm``.

    Q-learning goes straight to ``learning.qlearning.train_q``, whose memory budget is its own
    parameter; every other learner through ``learning.learners.train``.
    """
    if config.algorithm == "q-learning":
        return train_q(mdp, config, progress, memory_budget_bytes=memory_budget_bytes)
    try:  # imported on demand: only these learners need it
        module = importlib.import_module("learning.learners")
    except ModuleNotFoundError as exc:
        if exc.name != "learning.learners":
            raise
        raise WormdError(
            f"the {config.algorithm} learner is not available in this installation "
            "(learning.learners is missing); use --algorithm q-learning"
        ) from exc
    train: Learner = module.train
    return train(mdp, config, progress)


def _cmd_train(args: argparse.Namespace) -> int:
    mdp = make_mdp(args.segments, args.working, args.workers)
    q_learning = args.algorithm == "q-learning"
    config = TrainConfig(
        algorithm=args.algorithm,
        trials=args.trials,
        steps=args.steps,
        alpha=args.alpha
        if args.alpha is not None
        else (PAPER_ALPHA if q_learning else TrainConfig.alpha),
        gamma=args.gamma
        if args.gamma is not None
        else (PAPER_GAMMA if q_learning else TrainConfig.gamma),
        seed=args.seed,
        objective=args.objective,
        temperature=args.temperature,
        parallel_episodes=args.parallel
        if args.parallel is not None
        else (1 if q_learning else recommended_parallel_episodes(len(mdp.working))),
    )
    if q_learning:  # refuse before the outcome tables are computed
        check_memory_budget(mdp, args.memory_budget)
    if args.out is not None and not args.out.parent.is_dir():
        raise FileNotFoundError(f"cannot save to {args.out}: no directory {args.out.parent}")
    with progress_bar(config.trials, config.algorithm) as progress:
        result = run_training(mdp, config, progress, args.memory_budget)
    per_step, per_s = mdp.cycle_speed(result.greedy_cycle)
    if args.out is not None:
        save_result(args.out, mdp, result)
    payload = {
        "command": "train",
        "algorithm": config.algorithm,
        "config": config.as_dict(),
        "segments": mdp.params.n_segments,
        "working": list(mdp.working),
        "greedy_cycle": result.greedy_cycle,
        "greedy_gait_deg": _gait_rows(mdp, result.greedy_cycle),
        "mm_per_step": per_step,
        "mm_per_s": per_s,
        "wall_s": result.wall_s,
        "table_bytes": result.table_bytes,
        "last_trial_reward": float(result.trial_rewards[-1]),
        "out": None if args.out is None else str(args.out),
    }
    text = "\n".join(
        [
            f"trained {config.algorithm} on {_robot_line(mdp)}: {config.trials} trials x "
            f"{config.steps} steps in {result.wall_s:.2f} s",
            f"table: {format_bytes(result.table_bytes)}",
            f"greedy gait, {len(result.greedy_cycle)} steps (segment angles in deg, tail first):",
            _format_gait(mdp, result.greedy_cycle),
            f"speed: {_speed_text(per_step, per_s)}",
        ]
        + ([f"saved to {args.out}"] if args.out is not None else [])
    )
    _emit(args, payload, text)
    return 0


# ----------------------------------------------------------------------------------- eval


def _load_for(
    file: Path, segments: int | None, working: Sequence[int] | None
) -> tuple[StoredPolicy, GaitMDP]:
    """Load ``file``; with ``segments`` or ``working`` given, check it was learned for them."""
    stored = load(file)
    if segments is None and working is None:
        return stored, stored.make_mdp()
    robot = make_mdp(segments if segments is not None else stored.params.n_segments, working)
    stored.check_compatible(robot, f"policy file {file}")
    return stored, robot


def _greedy_cycle(stored: StoredPolicy, mdp: GaitMDP) -> list[int]:
    if stored.kind != "policy" or stored.algorithm is None:
        return stored.greedy_cycle
    steps = stored.config.steps if stored.config is not None else len(stored.greedy_path)
    _path, cycle = greedy_gait(stored.algorithm, stored.arrays, mdp, steps)
    return cycle


def _describe_stored(stored: StoredPolicy) -> str:
    if stored.kind == "gait":
        return f"gait {stored.name!r}"
    return f"{stored.algorithm} policy"


def _cmd_eval(args: argparse.Namespace) -> int:
    stored, mdp = _load_for(args.file, args.segments, args.working)
    cycle = _greedy_cycle(stored, mdp)
    per_step, per_s = mdp.cycle_speed(cycle)
    payload = {
        "command": "eval",
        "file": str(args.file),
        "kind": stored.kind,
        "algorithm": stored.algorithm,
        "name": stored.name,
        "config": stored.config.as_dict() if stored.config is not None else None,
        "segments": mdp.params.n_segments,
        "working": list(mdp.working),
        "greedy_cycle": cycle,
        "greedy_gait_deg": _gait_rows(mdp, cycle),
        "mm_per_step": per_step,
        "mm_per_s": per_s,
    }
    text = "\n".join(
        [
            f"{args.file}: {_describe_stored(stored)} for {_robot_line(mdp)}",
            f"greedy gait, {len(cycle)} steps (segment angles in deg, tail first):",
            _format_gait(mdp, cycle),
            f"speed: {_speed_text(per_step, per_s)}",
        ]
    )
    _emit(args, payload, text)
    return 0


# ----------------------------------------------------------------------------------- optimum


def _check_optimum_size(mdp: GaitMDP) -> None:
    if mdp.k > MAX_OPTIMUM_SEGMENTS:
        raise ValueError(
            f"the exact optimum is offered for at most {MAX_OPTIMUM_SEGMENTS} working segments "
            f"(6^k states, a dense 6^k x 6^k table), and this robot has {mdp.k} working: give "
            "--segments 3 or 4, or fewer --working"
        )


def _cmd_optimum(args: argparse.Namespace) -> int:
    mdp = make_mdp(args.segments, args.working, args.workers)
    _check_optimum_size(mdp)
    started = time.perf_counter()
    best = optimum(mdp, args.objective, method=args.method)
    wall_s = time.perf_counter() - started
    payload = {
        "command": "optimum",
        "segments": mdp.params.n_segments,
        "working": list(mdp.working),
        "objective": args.objective,
        "method": args.method,
        "cycle": list(best.cycle),
        "gait_deg": _gait_rows(mdp, best.cycle),
        "mm_per_step": best.mm_per_step,
        "mm_per_s": best.mm_per_s,
        "wall_s": wall_s,
    }
    text = "\n".join(
        [
            f"best cycle in {UNITS[args.objective]} for {_robot_line(mdp)} ({args.method}, "
            f"{wall_s:.2f} s with the outcome tables):",
            _format_gait(mdp, best.cycle),
            f"speed: {_speed_text(best.mm_per_step, best.mm_per_s)}",
        ]
    )
    _emit(args, payload, text)
    return 0


# ----------------------------------------------------------------------------------- compare


def _fraction(value: float, best: CycleResult | None, key: str) -> float | None:
    if best is None:
        return None
    reference: float = getattr(best, key)
    return value / reference if reference > 0 else None


def _cmd_compare(args: argparse.Namespace) -> int:
    mdp = make_mdp(args.segments, args.working, args.workers)
    policies = [(path, load(path, mdp)) for path in args.policy]  # fail early on a bad file
    best_step: CycleResult | None = None
    best_s: CycleResult | None = None
    if mdp.k <= MAX_OPTIMUM_SEGMENTS:
        best_step = optimum(mdp, "mm_per_step", method=args.method)
        best_s = optimum(mdp, "mm_per_s", method=args.method)
    entries: list[tuple[str, Sequence[int]]] = []
    if best_step is not None and best_s is not None:
        entries += [("optimum (mm/step)", best_step.cycle), ("optimum (mm/s)", best_s.cycle)]
    reference: list[Baseline] = baselines(mdp)
    entries += [(b.name, b.cycle) for b in reference]
    entries += [(str(path), _greedy_cycle(stored, mdp)) for path, stored in policies]
    rows: list[dict[str, Any]] = []
    for name, cycle in entries:
        per_step, per_s = mdp.cycle_speed(cycle)
        rows.append(
            {
                "name": name,
                "steps": len(cycle),
                "cycle": list(cycle),
                "gait_deg": _gait_rows(mdp, cycle),
                "mm_per_step": per_step,
                "mm_per_s": per_s,
                "fraction_of_optimum_mm_per_step": _fraction(per_step, best_step, "mm_per_step"),
                "fraction_of_optimum_mm_per_s": _fraction(per_s, best_s, "mm_per_s"),
            }
        )
    payload = {
        "command": "compare",
        "segments": mdp.params.n_segments,
        "working": list(mdp.working),
        "optimum_available": best_step is not None,
        "rows": rows,
    }
    width = max(len(row["name"]) for row in rows)

    def pct(x: float | None) -> str:
        return f"{100 * x:9.1f}%" if x is not None else f"{'-':>10}"

    lines = [
        f"{_robot_line(mdp)}:",
        f"{'gait':<{width}} {'steps':>5} {'mm/step':>8} {'mm/s':>7} "
        f"{'of best/step':>12} {'of best/s':>10}",
    ]
    for row in rows:
        lines.append(
            f"{row['name']:<{width}} {row['steps']:>5} {row['mm_per_step']:8.2f} "
            f"{row['mm_per_s']:7.1f} {pct(row['fraction_of_optimum_mm_per_step']):>12} "
            f"{pct(row['fraction_of_optimum_mm_per_s'])}"
        )
    if best_step is None:
        lines.append(
            f"(no exact optimum for {mdp.k} working segments: at most {MAX_OPTIMUM_SEGMENTS})"
        )
    _emit(args, payload, "\n".join(lines))
    return 0


# ----------------------------------------------------------------------------------- plot


def _cmd_plot(args: argparse.Namespace) -> int:
    from learning import plots  # noqa: PLC0415  (matplotlib, optional, only when drawing)

    stored = load(args.file)
    mdp = stored.make_mdp()
    if stored.trial_rewards.size == 0 and not stored.greedy_path:
        raise ValueError(f"{args.file} holds no training run to plot")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    stem = args.file.stem
    label = _describe_stored(stored)
    files: list[Path] = []
    if stored.trial_rewards.size:
        files.append(
            plots.plot_rewards(
                stored.trial_rewards,
                args.out_dir / f"{stem}-rewards.png",
                f"summed reward per trial: {label}, {_robot_line(mdp)}",
            )
        )
    files.append(
        plots.plot_angles(
            mdp.angles_deg(stored.greedy_path),
            mdp.working_mask,
            args.out_dir / f"{stem}-angles.png",
            f"segment angles (deg) over the greedy episode: {label}",
        )
    )
    payload = {"command": "plot", "file": str(args.file), "files": [str(f) for f in files]}
    _emit(args, payload, "\n".join(f"wrote {f}" for f in files))
    return 0


# ----------------------------------------------------------------------------------- main

_COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "train": _cmd_train,
    "eval": _cmd_eval,
    "optimum": _cmd_optimum,
    "compare": _cmd_compare,
    "plot": _cmd_plot,
}


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``wormlearn`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    workers = 1
    try:
        args = build_parser().parse_args(argv)
        workers = getattr(args, "workers", 1)
        return _COMMANDS[args.command](args)
    except SystemExit as exc:  # argparse: --help, or a usage error already printed
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # e.g. piped into head: the reader left
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    except (WormdError, ValueError, OSError, MemoryError) as exc:
        print(f"{PROG}: {_one_line(exc)}", file=sys.stderr, flush=True)
        return EXIT_USAGE
    finally:
        if workers > 1:
            shutdown_workers()


if __name__ == "__main__":
    sys.exit(main())
