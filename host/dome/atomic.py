"""The project's JSON/file plumbing: atomic writes (a file under its final name is either the old one or complete,
never partial: temp file in the same folder, fsync, rename, fsync of the folder) and reading a schema-versioned
JSON file with a plain error."""
from __future__ import annotations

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


def atomic_write_bytes(path: Path, data: bytes):
    """Write data to path so that path is either absent/old or complete, never partial."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.part{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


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
