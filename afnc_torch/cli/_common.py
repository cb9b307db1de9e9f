"""Helpers shared by the subcommands: reading ``--config`` JSON, and the run directories.

Every command that writes a run writes it to ``<logdir>/<command>/<timestamp>[_<tag>]/`` (timestamp
``%Y%m%d-%H%M%S``; a second run in the same second gets ``-2``, ``-3``, ...), made by :func:`run_dir`.
A command creates its run directory only after its settings are validated, inside
:func:`removing_on_failure`, so a failed command leaves no half-written run behind.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import time
from pathlib import Path
from typing import Any

from .. import jsonio

__all__ = ["read_json", "removing_on_failure", "run_dir"]


def read_json(value: str, what: str = "--config") -> Any:
    """A JSON value from a file path, or inline when ``value`` starts with ``{`` (e.g. '{"lstsq": "basic"}').

    The strings "Infinity", "-Infinity" and "NaN" become floats (how :mod:`afnc_torch.jsonio` writes
    non-finite values), so every config.json a command wrote is read back as it was.

    Raises:
        FileNotFoundError: the path does not exist.
        ValueError: the text is not valid JSON.
    """
    text = value.strip()
    if text.startswith("{"):
        source = "inline JSON"
    else:
        path = Path(value)
        if not path.is_file():
            raise FileNotFoundError(f"{what}: no such config file: {value}")
        text, source = path.read_text(), str(path)
    try:
        return jsonio.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{what}: {source} is not valid JSON: {exc}") from None


def run_dir(logdir: str | Path, command: str, tag: str | None = None) -> Path:
    """Create and return a new run directory ``<logdir>/<command>/<timestamp>[_<tag>]``.

    Args:
        logdir: the root of all runs (the commands' ``--logdir``, default ``runs``).
        command: the subcommand's name (``reproduce``, ``fit``, ...).
        tag: optional suffix (``--tag``); empty or None for none. It must not contain a path separator.
    """
    tag = tag or ""
    if "/" in tag or "\\" in tag or tag in (".", ".."):
        raise ValueError(f"--tag must be a plain name (no path separators), got {tag!r}")
    name = time.strftime("%Y%m%d-%H%M%S") + (f"_{tag}" if tag else "")
    root = Path(logdir) / command
    root.mkdir(parents=True, exist_ok=True)
    out, k = root / name, 1
    while True:
        try:
            out.mkdir()
            return out
        except FileExistsError:
            k += 1
            out = root / f"{name}-{k}"


@contextlib.contextmanager
def removing_on_failure(path: str | Path):
    """Remove the run directory ``path`` (and everything in it) if the block raises, then re-raise."""
    try:
        yield Path(path)
    except BaseException:
        shutil.rmtree(path, ignore_errors=True)
        raise
