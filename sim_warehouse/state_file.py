"""State files: named numpy arrays and a JSON document in one .npz, written atomically.

Every checkpoint of the project is one (the WMS's agents and learners, fed_server's rounds).

No code runs on reading one. A checkpoint's path can come from a ROS parameter, so whoever
can set it must not be able to run code by naming a file: pickles (torch.save, np.save of
objects) would. :func:`load` reads only a zip archive of .npy arrays with
``allow_pickle=False`` and a JSON document; anything else, a crafted pickle included, is
refused before a byte of it is interpreted.

Writes are atomic. A crash between creating a file and writing it leaves 0 bytes, and a
rename that reaches the disk before the data does leaves the same after a power loss. So
:func:`write_atomic` writes a temporary file in the same directory, flushes and fsyncs it,
renames it over the old one (os.replace) and fsyncs the directory; a write that fails
removes its temporary file and leaves the old file as it was.

RNG states are arrays too: :func:`rng_state` and :func:`set_rng_state` turn a numpy
Generator's PCG64 state into six uint64 words and back.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO

import numpy as np

META = "__meta__"
"""the archive entry holding the JSON document (a 0-d unicode array)"""
_ZIP_MAGIC = b"PK\x03\x04"   # what np.savez writes first; a pickle or an .npy starts otherwise
_MASK64 = (1 << 64) - 1


def write_atomic(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> None:
    """write(file) into a temporary file beside `path`, fsync it, rename it to `path`.
    Either the new file is complete at `path` or the old one is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # a name no other writer uses; O_EXCL never opens someone else's file; 0o666 & ~umask
    # gives the file the mode any other new file gets (mkstemp would make it 0600)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:  # the rename itself survives a power loss only once the directory is on disk
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def save(path: str | os.PathLike, meta: Mapping, arrays: Mapping[str, np.ndarray]) -> None:
    """Write `meta` (JSON-able) and `arrays` (no object arrays) atomically to `path`."""
    if META in arrays:
        raise ValueError(f"array name {META!r} is reserved")
    entries = {META: np.array(json.dumps(meta)), **arrays}
    write_atomic(path, lambda f: np.savez(f, allow_pickle=False, **entries))


class StateFileError(ValueError):
    """A state file that cannot be read: "'<path>': <reason>", one line."""

    def __init__(self, path: Path, reason: str):
        super().__init__(f"{str(path)!r}: {reason}")
        self.reason = reason


def load(path: str | os.PathLike) -> tuple[dict, dict[str, np.ndarray]]:
    """(meta, arrays) of a :func:`save` file; StateFileError when it is missing, empty,
    not a state file or damaged."""
    path = Path(path)
    if not path.is_file():
        raise StateFileError(path, "no such file")
    try:
        with open(path, "rb") as f:
            head = f.read(len(_ZIP_MAGIC))
    except OSError as e:
        raise StateFileError(path, f"unreadable ({_one_line(e)})") from None
    if not head:
        raise StateFileError(path, "empty file (a write that never finished?)")
    if head != _ZIP_MAGIC:
        raise StateFileError(path, "unreadable (not an .npz state file; pickles and other "
                                   "formats are refused unread)")
    try:
        with np.load(path, allow_pickle=False) as z:
            # np.load would give a member that is no .npy as its bytes: refuse it unread
            other = [n for n in z.zip.namelist() if not n.endswith(".npy")]
            if other:
                raise _Damaged(f"entry {other[0]!r} is not an array")
            arrays = {name: z[name] for name in z.files}
        if META not in arrays:
            raise _Damaged(f"no {META} entry")
        entry = arrays.pop(META)
        if entry.dtype.kind != "U" or entry.ndim != 0:
            raise _Damaged(f"{META} is {entry.dtype} {entry.shape}, not a string")
        meta = json.loads(str(entry))
        if not isinstance(meta, dict):
            raise _Damaged(f"{META} is not a JSON object")
    except Exception as e:  # a truncated or damaged archive: BadZipFile, EOFError, zlib ...
        raise StateFileError(path, f"unreadable ({_one_line(e)})") from None
    return meta, arrays


class _Damaged(Exception):
    """A reason of load's own, said without an exception name."""


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())[:200]
    if isinstance(e, _Damaged):
        return text
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def rng_state(rng: np.random.Generator) -> np.ndarray:
    """A PCG64 Generator's whole state as six uint64 words: state (high, low), increment
    (high, low), has_uint32, uinteger."""
    s = rng.bit_generator.state
    if s["bit_generator"] != "PCG64":
        raise ValueError(f"rng_state: {s['bit_generator']}: only PCG64 is supported")
    state, inc = s["state"]["state"], s["state"]["inc"]
    return np.array([state >> 64, state & _MASK64, inc >> 64, inc & _MASK64,
                     s["has_uint32"], s["uinteger"]], np.uint64)


def set_rng_state(rng: np.random.Generator, words: np.ndarray) -> None:
    """Set a PCG64 Generator to a :func:`rng_state`; ValueError for words of another shape."""
    words = np.asarray(words)
    if words.shape != (6,) or words.dtype != np.uint64:
        raise ValueError(f"rng state {words.dtype} {words.shape}: expected 6 uint64 words")
    w = [int(x) for x in words]
    rng.bit_generator.state = {"bit_generator": "PCG64",
                               "state": {"state": (w[0] << 64) | w[1], "inc": (w[2] << 64) | w[3]},
                               "has_uint32": w[4], "uinteger": w[5]}
