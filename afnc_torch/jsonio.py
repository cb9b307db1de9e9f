"""Standard JSON in and out: the one writer of every JSON file the package writes, and its reader.

JSON (RFC 8259) has no NaN or infinity; Python's ``json`` writes the non-standard tokens ``NaN`` and
``Infinity`` unless told ``allow_nan=False``, and ``jq``, JavaScript and strict parsers refuse them. Here a
non-finite float is written as a *string*:

=================  ================
float              written as
=================  ================
``math.inf``       ``"Infinity"``
``-math.inf``      ``"-Infinity"``
``math.nan``       ``"NaN"``
=================  ================

so a config such as ``{"afnc": {"kappa": "Infinity", "learn_gate": "Infinity"}}`` is standard JSON, and
:func:`loads` / :func:`read_json` (what ``--config`` uses) turn exactly these three strings back into
floats. :func:`write_json` writes atomically (a temporary file in the same folder, then a rename), so a
reader never sees half a file and a failed write leaves the old file (or none).

Also encoded: tuples (as lists), tensors and numpy arrays or scalars (``tolist()``), paths (``str``) and
dataclass instances (``dataclasses.asdict``); anything else raises TypeError before a byte is written.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["NONFINITE", "decode", "dumps", "encode", "loads", "read_json", "write_json"]

#: the strings that stand for the non-finite floats (written by :func:`encode`, read by :func:`decode`)
NONFINITE: dict[str, float] = {"Infinity": math.inf, "-Infinity": -math.inf, "NaN": math.nan}


def _float(v: float) -> float | str:
    if math.isfinite(v):
        return v
    if math.isnan(v):
        return "NaN"
    return "Infinity" if v > 0 else "-Infinity"


def encode(obj: Any) -> Any:
    """``obj`` as plain JSON values (dicts, lists, str, numbers, bool, None); non-finite floats as strings."""
    if obj is None or isinstance(obj, (bool, str, int)):
        return obj
    if isinstance(obj, float):
        return _float(obj)
    if isinstance(obj, dict):
        return {str(k) if not isinstance(k, str) else k: encode(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [encode(v) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return encode(dataclasses.asdict(obj))
    tolist = getattr(obj, "tolist", None)  # torch tensors, numpy arrays and numpy scalars
    if callable(tolist):
        return encode(tolist())
    raise TypeError(f"cannot write {type(obj).__name__} as JSON: {obj!r}")


def dumps(obj: Any, *, indent: int | None = 2) -> str:
    """Standard JSON text of ``obj`` (see the module doc), ending in a newline."""
    return json.dumps(encode(obj), indent=indent, allow_nan=False) + "\n"


def write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2) -> Path:
    """Write ``obj`` as standard JSON to ``path`` atomically (temporary file, then ``os.replace``).

    The parent folder is created if needed. Raises TypeError (nothing written) for a value JSON cannot
    hold. Returns the path.
    """
    text = dumps(obj, indent=indent)  # fails here, before anything is written
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def decode(obj: Any) -> Any:
    """Inverse of :func:`encode` on plain JSON values: the strings of :data:`NONFINITE` become floats."""
    if isinstance(obj, str):
        return NONFINITE.get(obj, obj)
    if isinstance(obj, dict):
        return {k: decode(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [decode(v) for v in obj]
    return obj


def loads(text: str) -> Any:
    """Parse JSON text and :func:`decode` it (the bare tokens NaN/Infinity, not JSON, are accepted too)."""
    return decode(json.loads(text))


def read_json(path: str | os.PathLike) -> Any:
    """:func:`loads` of a file's text."""
    return loads(Path(path).read_text())
