"""Saving and loading learned policies and gaits: a small, versioned, checksummed .npz format.

A file is a NumPy ``.npz`` archive (a zip of ``.npy`` arrays, read with ``allow_pickle=False``:
loading one never runs code) holding these members:

``meta``
    A 0-d unicode array: one JSON object (sorted keys) with
    ``format`` ("wormd-policy"), ``version`` (``FORMAT_VERSION``, an integer), ``kind``
    ("policy": a learner's tables; "gait": a cycle only), ``algorithm`` (one of
    ``learning.runs.ALGORITHMS``, or null for a gait), ``name`` (a gait's name, or null),
    ``config`` (the ``TrainConfig`` as a dict, or null), ``params`` (the ``RobotParams`` it was
    learned for: ``n_segments``, ``substep_deg`` and the ``geometry``, ``servo`` and ``course``
    fields, as nested dicts), ``working`` (the working segment indices, tail = 0),
    ``working_mask`` (one boolean per segment), ``levels_deg`` (the angle levels), ``rest_deg``
    (the failed segments' angle), ``greedy_cycle`` and ``greedy_path`` (states, as in
    ``learning.mdp``), ``wall_s``, ``table_bytes``, ``extra`` (the learner's JSON-able notes),
    ``arrays`` (the names of the learner's tables) and ``checksum``.
``greedy_cycle`` (int64, m), ``greedy_cycle_deg`` (float64, m x n)
    The greedy gait as states and as every segment's angle per step (tail first, degrees).
``greedy_path`` (int64, up to ``config.steps``)
    The greedy episode from the all-contracted start (Figures 9, 10 and 12).
``trial_rewards`` (float64, one per trial; empty for a gait)
    The summed reward of each training trial (Figures 7 and 8).
``array.<name>``
    Each of the learner's tables, e.g. ``array.q`` for Q-learning, ``array.mean`` and
    ``array.sigma`` for the Actor-Critic.

``checksum`` is the SHA-256 of the meta object without it (canonical JSON) followed by every other
member's name, dtype, shape and bytes, in name order: a file altered after it was written is
refused even where the zip's CRCs agree.

Writes are atomic: the archive goes to a temporary file in the target's directory, is flushed to
disk and then renamed over the target (``os.replace``), so a reader sees the old file or the new
one, never half of one. Loading raises ``PolicyFileError`` for anything that is not a readable
file of this format and version (missing, truncated, corrupt, another format, a newer version,
a bad checksum), and ``PolicyMismatchError``, naming every difference, when the MDP it is to be
used with has another geometry, servo, course, segment count, working mask or set of levels.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import stat
import tempfile
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from learning.mdp import GaitMDP
from learning.policy import greedy_actions
from learning.runs import ALGORITHMS, TrainConfig, TrainResult
from wormcore.errors import WormdError
from wormcore.params import Course, Geometry, RobotParams, ServoSpec

FORMAT_NAME = "wormd-policy"
FORMAT_VERSION = 1
KINDS = ("policy", "gait")
_ARRAY_PREFIX = "array."
_FIXED_MEMBERS = ("greedy_cycle", "greedy_cycle_deg", "greedy_path", "trial_rewards")

AnyArray = npt.NDArray[Any]

#: The largest policy or gait file read (a six-segment policy is about 2 MB).
MAX_FILE_BYTES = 64 * 1024 * 1024
#: The largest a member of the archive may be once decompressed (checked before it is).
MAX_MEMBER_BYTES = 256 * 1024 * 1024
#: The most all members of an archive may decompress to, unless the reader asks for less (the
#: daemon does: :func:`load`'s ``max_decompressed_bytes``).
MAX_DECOMPRESSED_BYTES = 16 * MAX_FILE_BYTES
#: Permission bits of a written file, before the umask: the daemon's group may read it.
FILE_MODE = 0o640


class PolicyFileError(WormdError):
    """A file that is not a readable policy or gait of this format and version."""


class PolicyFileMissingError(PolicyFileError, FileNotFoundError):
    """The policy file does not exist (also a ``FileNotFoundError``)."""


class PolicyMismatchError(WormdError):
    """A policy learned for another robot, course or set of working segments."""


@dataclass
class StoredPolicy:
    """What a policy or gait file holds."""

    kind: str
    algorithm: str | None
    name: str | None
    config: TrainConfig | None
    params: RobotParams
    working: tuple[int, ...]
    levels_deg: tuple[float, ...]
    rest_deg: float
    greedy_cycle: list[int]
    greedy_path: list[int]
    trial_rewards: npt.NDArray[np.float64]
    arrays: dict[str, AnyArray] = field(default_factory=dict)
    wall_s: float = 0.0
    table_bytes: int = 0
    extra: dict[str, Any] = field(default_factory=dict)
    version: int = FORMAT_VERSION

    @property
    def working_mask(self) -> tuple[bool, ...]:
        """One flag per segment, tail first: True where the segment works."""
        return tuple(i in self.working for i in range(self.params.n_segments))

    def make_mdp(self, workers: int = 1) -> GaitMDP:
        """The MDP this was learned on (outcome tables are computed only when asked for)."""
        return GaitMDP(self.params, self.working, self.levels_deg, self.rest_deg, workers)

    def mismatches(self, mdp: GaitMDP) -> list[str]:
        """Every way in which ``mdp`` differs from what this was learned for (empty: none)."""
        return _differences(
            _describe(self.params, self.working, self.levels_deg, self.rest_deg),
            _describe(mdp.params, mdp.working, mdp.levels_deg, mdp.rest_deg),
        )

    def factored_tables(self) -> dict[str, AnyArray]:
        """The factored Actor-Critic's tables (actor ``mean``, critic ``value``, ...) that a warm
        start or the online refinement continues from; ``ValueError`` if the file has none (a
        gait alone, or another learner's tables)."""
        if self.algorithm != "actor-critic-factored" or "value" not in self.arrays:
            raise ValueError("the file holds a gait without a factored Actor-Critic's tables")
        return self.arrays

    def check_compatible(self, mdp: GaitMDP, source: str = "the policy") -> None:
        """Raise ``PolicyMismatchError`` naming the differences if ``mdp`` is another robot."""
        diffs = self.mismatches(mdp)
        if diffs:
            raise PolicyMismatchError(
                f"{source} was learned for another robot or working set: " + "; ".join(diffs)
            )


# ----------------------------------------------------------------------------------- saving


def save_result(path: str | os.PathLike[str], mdp: GaitMDP, result: TrainResult) -> Path:
    """Write a training result learned on ``mdp`` to ``path`` (atomically). Returns the path."""
    config = result.config
    meta = _base_meta(mdp, "policy")
    meta.update(
        algorithm=config.algorithm,
        config=config.as_dict(),
        greedy_cycle=[int(s) for s in result.greedy_cycle],
        greedy_path=[int(s) for s in result.greedy_path],
        wall_s=float(result.wall_s),
        table_bytes=int(result.table_bytes),
        extra=_jsonable(result.extra),
        arrays=sorted(result.arrays),
    )
    arrays = {f"{_ARRAY_PREFIX}{k}": np.asarray(v) for k, v in result.arrays.items()}
    arrays["trial_rewards"] = np.asarray(result.trial_rewards, dtype=np.float64)
    return _write(Path(path), mdp, meta, arrays)


def save_gait(path: str | os.PathLike[str], mdp: GaitMDP, cycle: Sequence[int], name: str) -> Path:
    """Write a gait (a cycle of states of ``mdp``) to ``path`` (atomically). Returns the path."""
    if not cycle:
        raise ValueError("a gait needs at least one step")
    for state in cycle:
        mdp.levels_of(int(state))  # raises for a state outside the MDP
    meta = _base_meta(mdp, "gait")
    meta.update(
        name=name, greedy_cycle=[int(s) for s in cycle], greedy_path=[int(s) for s in cycle]
    )
    return _write(Path(path), mdp, meta, {"trial_rewards": np.zeros(0)})


def _base_meta(mdp: GaitMDP, kind: str) -> dict[str, Any]:
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "kind": kind,
        "algorithm": None,
        "name": None,
        "config": None,
        "params": params_to_dict(mdp.params),
        "working": list(mdp.working),
        "working_mask": list(mdp.working_mask),
        "levels_deg": list(mdp.levels_deg),
        "rest_deg": mdp.rest_deg,
        "greedy_cycle": [],
        "greedy_path": [],
        "wall_s": 0.0,
        "table_bytes": 0,
        "extra": {},
        "arrays": [],
    }


def _umask() -> int:
    """The process's umask (read by setting it, then putting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _fsync_directory(directory: Path) -> None:
    """Make a rename in ``directory`` durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write(path: Path, mdp: GaitMDP, meta: dict[str, Any], arrays: dict[str, AnyArray]) -> Path:
    arrays["greedy_cycle"] = np.asarray(meta["greedy_cycle"], dtype=np.int64)
    arrays["greedy_path"] = np.asarray(meta["greedy_path"], dtype=np.int64)
    arrays["greedy_cycle_deg"] = mdp.angles_deg(arrays["greedy_cycle"]).reshape(
        -1, mdp.params.n_segments
    )
    meta["checksum"] = _checksum(meta, arrays)
    members = {"meta": np.array(json.dumps(meta, sort_keys=True)), **arrays}
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            np.savez_compressed(handle, allow_pickle=False, **members)
            handle.flush()
            os.fchmod(handle.fileno(), FILE_MODE & ~_umask())  # mkstemp makes it 0600
            os.fsync(handle.fileno())
        os.replace(tmp_name, path)
        _fsync_directory(path.parent)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return path


# ----------------------------------------------------------------------------------- loading


def load(
    path: str | os.PathLike[str],
    mdp: GaitMDP | None = None,
    *,
    max_decompressed_bytes: int = MAX_DECOMPRESSED_BYTES,
) -> StoredPolicy:
    """Read a policy or gait file; if ``mdp`` is given, check that it was learned for it.

    ``max_decompressed_bytes``: refuse, before decompressing anything, an archive whose members
    would take more than this in all (a small file can hold a huge array of zeros)."""
    file = Path(path)
    meta, members = _read(file, max_decompressed_bytes)
    stored = _parse(file, meta, members)
    if mdp is not None:
        stored.check_compatible(mdp, f"policy file {file}")
    return stored


def _kind_of(mode: int) -> str:
    for test, name in (
        (stat.S_ISLNK, "a symbolic link"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISDIR, "a directory"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def _open_regular(file: Path) -> int:
    """A descriptor of ``file`` if it is a regular file within :data:`MAX_FILE_BYTES`.

    Opened without following a symbolic link and without blocking (a FIFO would hang the
    reader), then checked on the descriptor, so the file cannot be swapped in between.
    """
    try:
        fd = os.open(file, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise PolicyFileMissingError(f"policy file {file} does not exist") from None
    except OSError as exc:
        try:
            mode = os.lstat(file).st_mode
        except OSError:
            mode = 0
        if stat.S_ISLNK(mode):
            raise PolicyFileError(
                f"{file} is a symbolic link: only regular files are read"
            ) from exc
        raise PolicyFileError(f"{file} cannot be opened: {_reason(exc)}") from exc
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise PolicyFileError(
                f"{file} is {_kind_of(info.st_mode)}: only regular files are read"
            )
        if info.st_size > MAX_FILE_BYTES:
            raise PolicyFileError(
                f"{file} has {info.st_size} bytes, more than a policy file may "
                f"({MAX_FILE_BYTES}); it is not one of wormd's"
            )
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd


def _check_members(file: Path, handle: Any, max_total_bytes: int) -> None:
    """Refuse an archive whose members would decompress beyond :data:`MAX_MEMBER_BYTES`
    each or ``max_total_bytes`` in all, from the sizes its directory states (zipfile also stops
    reading a member at its stated size)."""
    if not zipfile.is_zipfile(handle):  # not an archive: np.load says what it is
        handle.seek(0)
        return
    handle.seek(0)
    with zipfile.ZipFile(handle) as archive:
        infos = archive.infolist()
    total = 0
    for info in infos:
        if info.file_size > MAX_MEMBER_BYTES:
            raise PolicyFileError(
                f"{file}: member {info.filename} would decompress to {info.file_size} bytes, "
                f"more than a policy file holds ({MAX_MEMBER_BYTES}); not loaded"
            )
        total += info.file_size
    if total > max_total_bytes:
        raise PolicyFileError(
            f"{file} would decompress to {total} bytes in all, more than a policy file of this "
            f"robot holds ({max_total_bytes}); not loaded"
        )
    handle.seek(0)


def _read(file: Path, max_total_bytes: int) -> tuple[dict[str, Any], dict[str, AnyArray]]:
    fd = _open_regular(file)
    try:
        with os.fdopen(fd, "rb") as handle:
            _check_members(file, handle, max_total_bytes)
            archive = np.load(handle, allow_pickle=False)
            if not isinstance(archive, np.lib.npyio.NpzFile):
                raise PolicyFileError(f"{file} holds a single .npy array, not a policy file")
            with archive:
                members = {name: archive[name] for name in archive.files}
    except PolicyFileError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise PolicyFileError(
            f"{file} is not a readable policy file (.npz): {_reason(exc)}"
        ) from exc
    raw = members.pop("meta", None)
    if raw is None or raw.shape != () or raw.dtype.kind != "U":
        raise PolicyFileError(f"{file} is an .npz archive but not a policy file: no meta record")
    try:
        meta = json.loads(str(raw))
    except ValueError as exc:
        raise PolicyFileError(f"{file}: the meta record is not valid JSON: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise PolicyFileError(f"{file} is an .npz archive but not a {FORMAT_NAME} file")
    version = meta.get("version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise PolicyFileError(f"{file}: format version {version!r} is not an integer")
    if version > FORMAT_VERSION:
        raise PolicyFileError(
            f"{file} has format version {version}, newer than this wormd reads "
            f"({FORMAT_VERSION}): upgrade wormd"
        )
    if version < 1:
        raise PolicyFileError(f"{file}: unknown format version {version}")
    expected = meta.pop("checksum", None)
    if expected != _checksum(meta, members):
        raise PolicyFileError(f"{file} is corrupt: its checksum does not match its contents")
    return meta, members


def _parse(file: Path, meta: dict[str, Any], members: dict[str, AnyArray]) -> StoredPolicy:
    try:
        kind = meta["kind"]
        if kind not in KINDS:
            raise ValueError(f"unknown kind {kind!r}")
        algorithm = meta["algorithm"]
        if kind == "policy" and algorithm not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {algorithm!r}")
        config = TrainConfig(**meta["config"]) if meta["config"] is not None else None
        stored = StoredPolicy(
            kind=kind,
            algorithm=algorithm,
            name=meta["name"],
            config=config,
            params=params_from_dict(meta["params"]),
            working=tuple(int(i) for i in meta["working"]),
            levels_deg=tuple(float(x) for x in meta["levels_deg"]),
            rest_deg=float(meta["rest_deg"]),
            greedy_cycle=[int(s) for s in meta["greedy_cycle"]],
            greedy_path=[int(s) for s in meta["greedy_path"]],
            trial_rewards=np.asarray(members["trial_rewards"], dtype=np.float64),
            arrays={name: members[f"{_ARRAY_PREFIX}{name}"] for name in meta["arrays"]},
            wall_s=float(meta["wall_s"]),
            table_bytes=int(meta["table_bytes"]),
            extra=dict(meta["extra"]),
            version=int(meta["version"]),
        )
        numbers = [*stored.levels_deg, stored.rest_deg, stored.wall_s]
        if not all(math.isfinite(x) for x in numbers):
            raise ValueError(f"levels, rest angle and wall time must be finite, got {numbers}")
        if abs(max(stored.levels_deg, default=0.0)) > 360.0 or abs(stored.rest_deg) > 360.0:
            raise ValueError(f"angle levels beyond a turn: {list(stored.levels_deg)}")
        for name in ("greedy_cycle_deg", "trial_rewards"):
            values = members.get(name)
            if values is not None and values.dtype.kind == "f" and not np.isfinite(values).all():
                raise ValueError(f"{name} holds values that are not finite")
        own = stored.make_mdp()  # validates working and levels; computes no outcomes
        for state in stored.greedy_cycle + stored.greedy_path:
            own.levels_of(state)
        if stored.kind == "policy" and stored.algorithm is not None:
            greedy_actions(stored.algorithm, stored.arrays, own)  # validates the table shapes
    except (KeyError, TypeError, ValueError) as exc:
        raise PolicyFileError(f"{file} has a malformed record: {_reason(exc)}") from exc
    return stored


# ----------------------------------------------------------------------------------- params


def params_to_dict(params: RobotParams) -> dict[str, Any]:
    """``RobotParams`` as plain nested dicts and lists (JSON-able)."""
    result: dict[str, Any] = _jsonable(dataclasses.asdict(params))
    return result


def params_from_dict(data: Mapping[str, Any]) -> RobotParams:
    """The inverse of ``params_to_dict``; unknown or missing fields raise ValueError/TypeError."""
    course = dict(data["course"])
    course["narrowings"] = tuple(tuple(float(x) for x in row) for row in course["narrowings"])
    return RobotParams(
        n_segments=int(data["n_segments"]),
        geometry=Geometry(**data["geometry"]),
        servo=ServoSpec(**data["servo"]),
        course=Course(**course),
        substep_deg=float(data["substep_deg"]),
    )


def _describe(
    params: RobotParams, working: Sequence[int], levels: Sequence[float], rest_deg: float
) -> dict[str, Any]:
    flat: dict[str, Any] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict):
            for key, item in value.items():
                walk(f"{prefix}.{key}" if prefix else key, item)
        else:
            flat[prefix] = value

    walk("", params_to_dict(params))
    flat["working segments"] = list(working)
    flat["angle levels (deg)"] = [float(x) for x in levels]
    flat["rest angle of failed segments (deg)"] = float(rest_deg)
    return flat


def _differences(learned: dict[str, Any], here: dict[str, Any]) -> list[str]:
    diffs = []
    for key in sorted(set(learned) | set(here), key=_field_order):
        a, b = learned.get(key), here.get(key)
        if a != b:
            diffs.append(f"{key} is {_show(a)} in the file but {_show(b)} here")
    return diffs


def _field_order(key: str) -> tuple[int, str]:
    # Segment count and working set first: the usual reasons, and what the user can change.
    first = ("n_segments", "working segments")
    return (first.index(key) if key in first else len(first), key)


def _show(value: Any) -> str:
    return "missing" if value is None else json.dumps(value)


# ----------------------------------------------------------------------------------- helpers


def _checksum(meta: Mapping[str, Any], members: Mapping[str, AnyArray]) -> str:
    digest = hashlib.sha256(json.dumps(meta, sort_keys=True).encode())
    for name in sorted(members):
        array = np.ascontiguousarray(members[name])
        digest.update(f"\0{name}\0{array.dtype.str}\0{array.shape}\0".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def _jsonable(value: Any) -> Any:
    """``value`` with tuples as lists and NumPy scalars and arrays as Python numbers and lists."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, str | int | float | bool):
        return value
    return str(value)


def _reason(exc: BaseException) -> str:
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
