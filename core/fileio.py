"""Small file helpers shared by the readers and writers: JSON with clear errors, atomic writes."""
from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path

from .errors import FormatError


def load_json(path: str | Path):
    path = Path(path)
    try:
        with open(path, "r", encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except json.JSONDecodeError as e:
        raise FormatError(path, "", f"malformed JSON at line {e.lineno} column {e.colno}: {e.msg}") from None


@contextmanager
def atomic_output(path: str | Path, mode: str = "w"):
    """Open a temporary file beside ``path``; it replaces ``path`` only if the block succeeds,
    so a crash never leaves a half-written output behind."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": ""})) as f:
            yield f
        tmp.replace(path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_json(path: str | Path, data, indent: int | None = None) -> None:
    with atomic_output(path) as f:
        json.dump(data, f, indent=indent)
