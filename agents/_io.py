"""Atomic file writes: a reader (or an interrupted run) never sees half a results file."""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from shields._io import write_atomic

__all__ = ["atomic_write_csv", "atomic_write_json", "atomic_write_text", "read_csv"]


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` atomically with the user's file mode (``shields._io``)."""
    write_atomic(path, text)


def atomic_write_json(path: str | os.PathLike[str], data: Any) -> None:
    """JSON with sorted keys and a trailing newline, so equal results give equal bytes."""
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True, default=_jsonable) + "\n")


def atomic_write_csv(
    path: str | os.PathLike[str], rows: Iterable[Mapping[str, Any]], fieldnames: Sequence[str]
) -> None:
    """Rows as CSV with a header, written atomically."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(fieldnames), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _fmt(row.get(k)) for k in fieldnames})
    atomic_write_text(path, buf.getvalue())


def read_csv(path: str | os.PathLike[str]) -> list[dict[str, float]]:
    """A numeric CSV (as written by this package) as a list of rows of floats."""
    with open(path, encoding="utf-8", newline="") as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def _fmt(value: Any) -> Any:
    # repr-exact floats keep the files byte-identical across processes for equal results.
    if isinstance(value, float):
        return repr(value)
    return value


def _jsonable(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"cannot write {type(value).__name__} as JSON")
