"""Writing result files: atomically (a killed job never leaves half a file), in one format.

Every file goes to a temporary name in the same folder, is flushed and fsync'ed, then
renamed over the target: readers see the old file or the new one, never a truncated one.
"""

import csv
import io
import json
import os
import tempfile
from pathlib import Path

import numpy as np


class JobError(RuntimeError):
    """A job cannot go on for a reason the user can act on; the message is one line."""


class MissingPrerequisite(JobError):
    """A job needs the output of another job; the message names the command to run first."""


class CheckpointMismatch(JobError):
    """A checkpoint was made under another config, code version or seed."""


def source_digest() -> str:
    """sha256 of the Python sources of the installed `jaxbrace` and `tuning` packages: the
    code version a checkpoint is tied to (it changes with any edit, in a wheel too)."""
    import hashlib

    import jaxbrace
    import tuning

    h = hashlib.sha256()
    for package in (jaxbrace, tuning):
        root = Path(package.__file__).parent
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode())
            h.update(path.read_bytes())
    return h.hexdigest()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()  # what open() would give: mkstemp's temp files are 0600


def write_bytes_atomic(path, data: bytes):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text_atomic(path, text: str):
    write_bytes_atomic(path, text.encode())


def _plain(o):
    """json default: numpy arrays and scalars as lists and numbers."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path, obj, indent=1, default=_plain):
    write_text_atomic(path, json.dumps(obj, indent=indent, default=default))


def write_csv(path, rows, float_format: str | None = "{:.6g}", columns=None):
    """rows: list of dicts; columns: the ones to write (default: every key, in order of
    first appearance). float_format=None writes floats as Python's repr (round-trips exactly)."""
    keys = list(columns) if columns is not None else []
    for row in rows if columns is None else ():
        keys += [k for k in row if k not in keys]
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\r\n")
    w.writeheader()
    for row in rows:
        row = {k: row.get(k, "") for k in keys}
        if float_format is not None:
            row = {k: (float_format.format(v) if isinstance(v, float) else v) for k, v in row.items()}
        w.writerow(row)
    write_text_atomic(path, buf.getvalue())
