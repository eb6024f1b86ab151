"""The project's one way to write a file atomically (a file under its final name is either the old one or complete,
never partial: a temp file in the same folder, fsync, rename, fsync of the folder), and reading a schema-versioned
JSON file with a plain error."""
from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import numpy as np


def fsync_dir(path: Path):
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def temp_path(path: Path) -> Path:
    """The temp file an atomic write of `path` goes through: hidden, beside it, named for the writing process and
    keeping the suffix (writers that choose the format by extension, OpenImageIO's, pick the right one). A crash
    leaves it behind; the session's owner clears such files (session.LEFTOVERS)."""
    path = Path(path)
    return path.with_name(f".{path.name}.part{os.getpid()}{path.suffix}")


def commit(tmp: Path, path: Path, durable: bool = True):
    """Rename the written temp file into place; durable: fsync it first and the folder after (durable=False: for
    scratch files read back at once, where an fsync can wait tens of ms on a busy disk)."""
    if durable:
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
    os.replace(tmp, path)
    if durable:
        fsync_dir(Path(path).parent)


@contextlib.contextmanager
def replacing(path: Path, durable: bool = True):
    """`with replacing(path) as tmp:` write the new file to tmp; on leaving it takes path's place (commit), and on
    an exception it is removed and path is left as it was."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        yield tmp
        commit(tmp, path, durable)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes, durable: bool = True):
    """Write data to path so that path is either absent/old or complete, never partial."""
    with replacing(path, durable) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def atomic_write_json(path: Path, obj):
    atomic_write_bytes(path, (json.dumps(obj, indent=1, default=json_default) + "\n").encode())


def json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def read_versioned_json(path: Path, schema: str, what: str, error: type = ValueError) -> dict:
    """The JSON object in `path`, whose "schema" must be `schema`; anything else raises `error` naming `what`
    (e.g. "calibration file") and the path."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise error(f"cannot read the {what} {path}: {exc}") from None
    if not isinstance(doc, dict) or doc.get("schema") != schema:
        found = doc.get("schema") if isinstance(doc, dict) else None
        raise error(f"{path}: schema {found!r}, this software reads {schema!r}")
    return doc
