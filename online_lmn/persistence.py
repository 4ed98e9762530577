"""Versioned JSON files, written atomically (temporary file in the same folder, fsync, rename). No pickle.

Every file is a JSON object with ``format`` (what it holds) and ``version``; readers check both and name the file
in every error.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

from .exceptions import ModelFileError

__all__ = ["dump_json_atomic", "load_json"]


def _finite_only(obj):
    """Reject NaN / inf before writing: JSON has no such numbers and a model must never contain them."""
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError("refusing to write a non-finite number")
    if isinstance(obj, dict):
        for v in obj.values():
            _finite_only(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            _finite_only(v)


def dump_json_atomic(obj: dict, path, *, allow_nan: bool = False) -> Path:
    """Write ``obj`` as JSON to ``path`` so that a crash leaves either the old or the new file, never half of one."""
    path = Path(path)
    if not allow_nan:
        _finite_only(obj)
    text = json.dumps(obj, indent=1, allow_nan=allow_nan)
    folder = path.parent if str(path.parent) else Path(".")
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:  # make the rename itself durable
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
    return path


def load_json(path, expected_format: str, supported_versions=(1,)) -> dict:
    """Read a versioned JSON file; raise :class:`ModelFileError` naming the file on any problem."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ModelFileError(f"{path}: cannot read: {err}") from err
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as err:
        raise ModelFileError(f"{path}: corrupt JSON at line {err.lineno}, column {err.colno}: {err.msg}") from err
    if not isinstance(obj, dict):
        raise ModelFileError(f"{path}: expected a JSON object, found {type(obj).__name__}")
    fmt = obj.get("format")
    if fmt != expected_format:
        raise ModelFileError(f"{path}: this is not a {expected_format} file (format {fmt!r})")
    if obj.get("version") not in supported_versions:
        raise ModelFileError(f"{path}: {expected_format} version {obj.get('version')!r} is not supported "
                             f"(this online_lmn reads version(s) {list(supported_versions)})")
    return obj
