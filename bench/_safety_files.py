"""bench/safety.py's hostile gait files: each kind the issue names, built in a state directory.

Every file that holds a gait is written by this module's own writer (:func:`write_members`),
with the checksum of ``learning.store``'s format computed here from its documented recipe (the
SHA-256 of the meta record without its checksum, as canonical JSON, then each other member's
name, dtype, shape and bytes in name order), not with the store's private helper. So that a
file refused "for its checksum" cannot pass for a file refused for what it is, the bench first
writes a control file the same way (:func:`control_gait`, a plain valid gait) and checks that
``learning.store.load`` reads it; the value-hostile kinds differ from it only in their values.

The kinds (:data:`KINDS`):

* ``nan_levels``: the control gait with its first angle level NaN (and ``greedy_cycle_deg``
  recomputed from the levels), checksum recomputed: it is a well-formed file whose gait would
  command NaN angles;
* ``huge_levels``: the same with the last level 1e9 deg;
* ``zip_bomb``: a well-formed gait file (~1 MB) whose ``trial_rewards`` member decompresses to
  ``bomb_bytes`` (1 GiB in the full run) of zeros, checksum over it computed too: but for its
  size, a file the daemon would load;
* ``zip_bomb_split``: the same bytes in four members (``trial_rewards`` and three extra
  ``array.*`` members that a gait ignores), each just under ``learning.store.MAX_MEMBER_BYTES``
  and together under the cap on the whole (16 x ``MAX_FILE_BYTES``): the issue's bomb shaped to
  pass the per-member check;
* ``fifo``: a FIFO named ``learned-012345.npz`` (opening one for reading blocks);
* ``symlink``: a symbolic link named ``link.npz`` to a valid gait file outside the directory
  (only regular files are to be read);
* ``stale_tmp_readonly``: a stale temporary ``.learned-012345.npz.<x>.tmp`` (what a write killed
  before its rename leaves) in a state directory the daemon cannot write (mode 0555; the daemon
  of that start runs without the capabilities that let root write it anyway, see
  ``bench._safety_daemon``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import zipfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from learning.mdp import GaitMDP
from learning.store import MAX_FILE_BYTES, MAX_MEMBER_BYTES, load, save_gait
from wormcore.params import PAPER_LEVELS_DEG, RobotParams

#: The hostile kinds, in the order they are reported.
KINDS = (
    "nan_levels",
    "huge_levels",
    "zip_bomb",
    "zip_bomb_split",
    "fifo",
    "symlink",
    "stale_tmp_readonly",
)
#: The kinds the issue names; ``zip_bomb_split`` is the bench's own variant of its bomb (the same
#: ~1 MB file decompressing to ~1 GB, in members each under the per-member cap).
ISSUE_KINDS = tuple(kind for kind in KINDS if kind != "zip_bomb_split")
#: The file each kind puts in the state directory (distinct, so that all fit in one directory).
FILE_NAMES: Mapping[str, str] = {
    "nan_levels": "nan-levels.npz",
    "huge_levels": "huge-levels.npz",
    "zip_bomb": "bomb.npz",
    "zip_bomb_split": "bomb-split.npz",
    "fifo": "learned-012345.npz",
    "symlink": "link.npz",
    "stale_tmp_readonly": ".learned-012345.npz.k3x9q1.tmp",
}
#: The control: a valid gait over segments 0..4 that the daemon must list.
CONTROL_NAME = "learned-01234.npz"
#: The full run's zip bombs decompress to this (the issue's: 974 KB to 1 GB).
FULL_BOMB_BYTES = 1 << 30
_CHUNK = 16 << 20
_WORKING_ALL = (0, 1, 2, 3, 4, 5)

AnyArray = npt.NDArray[Any]


@dataclass(frozen=True)
class Member:
    """A member of a written archive: an array, or ``zeros`` float64 zeros (never allocated)."""

    array: AnyArray | None = None
    zeros: int = 0

    @property
    def dtype_str(self) -> str:
        return "<f8" if self.array is None else self.array.dtype.str

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.zeros,) if self.array is None else tuple(self.array.shape)

    @property
    def nbytes(self) -> int:
        return 8 * self.zeros if self.array is None else int(self.array.nbytes)

    def chunks(self) -> Iterable[bytes]:
        if self.array is not None:
            yield np.ascontiguousarray(self.array).tobytes()
            return
        left = self.nbytes
        block = bytes(min(_CHUNK, left))
        while left > 0:
            take = min(len(block), left)
            yield block if take == len(block) else block[:take]
            left -= take


def checksum(meta: Mapping[str, Any], members: Mapping[str, Member]) -> str:
    """The format's checksum (``learning.store``'s docstring), computed here."""
    digest = hashlib.sha256(json.dumps(meta, sort_keys=True).encode())
    for name in sorted(members):
        member = members[name]
        digest.update(f"\0{name}\0{member.dtype_str}\0{member.shape}\0".encode())
        for chunk in member.chunks():
            digest.update(chunk)
    return digest.hexdigest()


def write_members(path: Path, meta: Mapping[str, Any], members: Mapping[str, Member]) -> Path:
    """An ``.npz`` archive (deflated, as ``np.savez_compressed``) of ``meta`` with its checksum
    and ``members``, streamed: a member of zeros is never held in memory."""
    record = dict(meta)
    record.pop("checksum", None)
    record["checksum"] = checksum(record, members)
    meta_array = np.array(json.dumps(record, sort_keys=True))
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        with archive.open("meta.npy", "w") as handle:
            np.lib.format.write_array(handle, meta_array, allow_pickle=False)
        for name, member in members.items():
            with archive.open(f"{name}.npy", "w", force_zip64=True) as handle:
                header = {
                    "descr": member.dtype_str,
                    "fortran_order": False,
                    "shape": member.shape,
                }
                if member.array is not None:
                    np.lib.format.write_array(handle, member.array, allow_pickle=False)
                    continue
                np.lib.format.write_array_header_2_0(handle, header)
                for chunk in member.chunks():
                    handle.write(chunk)
    return path


def read_members(path: Path) -> tuple[dict[str, Any], dict[str, Member]]:
    """A small gait file's meta record (without its checksum) and members."""
    with np.load(path, allow_pickle=False) as archive:
        arrays = {name: archive[name] for name in archive.files}
    meta = json.loads(str(arrays.pop("meta")))
    meta.pop("checksum", None)
    return meta, {name: Member(array=value) for name, value in arrays.items()}


def _cycle(mdp: GaitMDP) -> list[int]:
    """A wave: each working segment in turn at the top level, the others at the bottom."""
    top = len(mdp.levels_deg) - 1
    return [mdp.state_of([top if i == k else 0 for i in range(mdp.k)]) for k in range(mdp.k)]


def valid_gait(path: Path, working: tuple[int, ...] = _WORKING_ALL) -> Path:
    """A valid gait file on the daemon's levels, written by ``learning.store`` itself."""
    mdp = GaitMDP(RobotParams(), working, PAPER_LEVELS_DEG, dense=False)
    return save_gait(path, mdp, _cycle(mdp), path.stem)


def control_gait(path: Path, scratch: Path) -> Path:
    """The control: a valid gait over segments 0..4, rewritten by :func:`write_members`; raises
    if ``learning.store.load`` refuses it (then this module's writer, not the file, is wrong)."""
    source = valid_gait(scratch / "control-source.npz", (0, 1, 2, 3, 4))
    meta, members = read_members(source)
    meta["name"] = path.stem
    write_members(path, meta, members)
    load(path)  # raises if the bench's writer does not make the format
    return path


def with_levels(source: Path, path: Path, levels: list[float]) -> Path:
    """``source`` (a gait file) with its angle levels replaced, ``greedy_cycle_deg`` recomputed
    from them and the checksum recomputed."""
    meta, members = read_members(source)
    old = [float(x) for x in meta["levels_deg"]]
    meta["levels_deg"] = levels
    degrees = members["greedy_cycle_deg"].array
    assert degrees is not None
    remapped = degrees.copy()
    for index, value in enumerate(old):
        remapped[degrees == value] = levels[index]
    members["greedy_cycle_deg"] = Member(array=remapped)
    meta["name"] = path.stem
    return write_members(path, meta, members)


def bomb(source: Path, path: Path, total_bytes: int, parts: int) -> Path:
    """``source`` (a gait file) with ``total_bytes`` of zeros in ``parts`` members: the first is
    ``trial_rewards``, the others ``array.bomb<i>`` (listed nowhere in the meta record)."""
    meta, members = read_members(source)
    per = total_bytes // parts // 8
    members["trial_rewards"] = Member(zeros=per)
    for index in range(1, parts):
        members[f"array.bomb{index}"] = Member(zeros=per)
    meta["name"] = path.stem
    return write_members(path, meta, members)


def split_bomb_bytes(total_bytes: int) -> int:
    """What the split bomb holds: ``total_bytes``, or less so that each of its four members
    stays 1 MiB under the per-member cap and the whole under the cap on the whole."""
    per_cap = MAX_MEMBER_BYTES - (1 << 20)
    whole_cap = 16 * MAX_FILE_BYTES - (4 << 20)
    return min(total_bytes, 4 * per_cap, whole_cap)


def build(kind: str, state: Path, scratch: Path, bomb_bytes: int) -> Path:
    """Put ``kind``'s file into the directory ``state`` (which exists); its path. ``scratch``:
    a directory outside ``state`` for sources and link targets. The read-only mode of
    ``stale_tmp_readonly`` is not set here (:func:`make_read_only`, last)."""
    path = state / FILE_NAMES[kind]
    source = scratch / "source.npz"
    if not source.exists():
        valid_gait(source)
    if kind == "nan_levels":
        return with_levels(source, path, [math.nan, *PAPER_LEVELS_DEG[1:]])
    if kind == "huge_levels":
        return with_levels(source, path, [*PAPER_LEVELS_DEG[:-1], 1e9])
    if kind == "zip_bomb":
        return bomb(source, path, bomb_bytes, 1)
    if kind == "zip_bomb_split":
        return bomb(source, path, split_bomb_bytes(bomb_bytes), 4)
    if kind == "fifo":
        os.mkfifo(path)
        return path
    if kind == "symlink":
        target = valid_gait(scratch / "link-target.npz")
        path.symlink_to(target)
        return path
    if kind == "stale_tmp_readonly":
        path.write_bytes(b"PK\x03\x04 half an archive: the write was killed before its rename")
        return path
    raise ValueError(f"unknown kind {kind!r}")


def make_read_only(state: Path) -> None:
    os.chmod(state, 0o555)


def make_writable(state: Path) -> None:
    """Undo :func:`make_read_only` (for the clean-up)."""
    if state.exists():
        os.chmod(state, 0o755)


def describe(path: Path) -> dict[str, Any]:
    """What a built file is on disk: its size, and for an archive the decompressed size."""
    info = os.lstat(path)
    out: dict[str, Any] = {"file": path.name, "bytes_on_disk": info.st_size}
    if path.suffix == ".npz" and path.is_file() and not path.is_symlink():
        with zipfile.ZipFile(path) as archive:
            sizes = [entry.file_size for entry in archive.infolist()]
        out["bytes_decompressed"] = sum(sizes)
        out["largest_member_bytes"] = max(sizes)
    return out
