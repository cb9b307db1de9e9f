"""Helpers shared by the subcommands."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def read_json(value: str, what: str = "--config") -> Any:
    """A JSON value from a file path, or inline when ``value`` starts with ``{`` (e.g. '{"lstsq": "basic"}').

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
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{what}: {source} is not valid JSON: {exc}") from None
