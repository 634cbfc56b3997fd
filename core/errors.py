"""The error every reader raises for bad input, naming the file and the field."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence


class FormatError(ValueError):
    """Bad content in an input file: ``<file>: <field>: <what is wrong>``."""

    def __init__(self, path: str | Path | None, field: str, message: str):
        self.path = None if path is None else str(path)
        self.field = field
        self.message = message
        where = f"{self.path}: " if self.path else ""
        super().__init__(f"{where}{field}: {message}" if field else f"{where}{message}")


def require(mapping: Any, key: str, path, field: str) -> Any:
    """``mapping[key]``, or a FormatError naming ``field.key`` when it is missing."""
    if not isinstance(mapping, dict):
        raise FormatError(path, field, f"expected an object, got {type(mapping).__name__}")
    if key not in mapping:
        raise FormatError(path, f"{field}.{key}" if field else key, "missing")
    return mapping[key]


def float_vector(value: Any, length: int | None, path, field: str) -> list[float]:
    """A list of finite floats of the given length (any length when None)."""
    if not isinstance(value, Sequence) or isinstance(value, (str, bytes)):
        raise FormatError(path, field, f"expected a list of numbers, got {type(value).__name__}")
    if length is not None and len(value) != length:
        raise FormatError(path, field, f"expected {length} numbers, got {len(value)}")
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise FormatError(path, f"{field}[{i}]", f"expected a number, got {v!r}")
        if not math.isfinite(v):
            raise FormatError(path, f"{field}[{i}]", f"not finite ({v})")
        out.append(float(v))
    return out


# Files round quaternions to a few decimals; anything further from unit length
# is a wrong value, not rounding, and would silently change the scored angle.
UNIT_QUATERNION_TOLERANCE = 1e-3


def unit_quaternion(value: Any, path, field: str) -> list[float]:
    q = float_vector(value, 4, path, field)
    norm = math.sqrt(sum(c * c for c in q))
    if abs(norm - 1.0) > UNIT_QUATERNION_TOLERANCE:
        raise FormatError(path, field, f"quaternion is not unit length (norm {norm:.6f})")
    return q


def positive_vector(value: Any, length: int, path, field: str) -> list[float]:
    v = float_vector(value, length, path, field)
    if any(c <= 0 for c in v):
        raise FormatError(path, field, f"expected positive values, got {v}")
    return v
