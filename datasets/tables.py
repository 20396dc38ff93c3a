"""CSV tables of poses and locations: one reader and one number parser for every layout.

Errors name the file and the line, and say what was expected and what was found.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator
from decimal import Decimal, InvalidOperation
from pathlib import Path

from datasets.errors import DatasetError


def read_rows(path: str | Path, required: tuple[str, ...]) -> Iterator[tuple[int, dict[str, str]]]:
    """(line number, row) of a CSV whose header must name ``required``; blank lines are skipped.

    Raises:
        DatasetError: a missing or empty file, a header without a required column, or a row
            with more or fewer values than the header (file and line named).
    """
    path = Path(path)
    try:
        handle = path.open(newline="")
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such file, expected a CSV with columns {','.join(required)}") from None
    with handle:
        reader = csv.reader(handle)
        try:
            header = next(reader, None)
        except (csv.Error, UnicodeDecodeError) as e:
            raise DatasetError(f"{path}:1: expected a CSV header, found unreadable text ({e})") from None
        if header is None:
            raise DatasetError(f"{path}:1: empty file, expected a header {','.join(required)}")
        header = [h.strip() for h in header]
        missing = [c for c in required if c not in header]
        if missing:
            raise DatasetError(f"{path}:1: header {','.join(header)} lacks column(s) {','.join(missing)}")
        while True:
            try:
                row = next(reader)
            except StopIteration:
                return
            except (csv.Error, UnicodeDecodeError) as e:
                raise DatasetError(f"{path}:{reader.line_num}: expected a CSV row, found unreadable text ({e})") from None
            line = reader.line_num
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != len(header):
                raise DatasetError(f"{path}:{line}: {len(row)} values, expected {len(header)} ({','.join(header)})")
            yield line, dict(zip(header, (c.strip() for c in row), strict=True))


def number(path: str | Path, line: int, row: dict[str, str], key: str, kind: type = float):
    """Column ``key`` of a row as a finite float, or as an exact int when ``kind`` is int.

    Integers are parsed exactly: a nanosecond timestamp such as ``1317067470123456789`` keeps
    every digit (``int(float(text))`` would not), and ``1.5e3`` is accepted as 1500 while
    ``1.5`` is refused.

    Raises:
        DatasetError: an empty, non-numeric, non-finite or (for int) fractional value.
    """
    text = row.get(key, "")
    if kind is int:
        try:
            return int(text)
        except ValueError:
            pass
        try:
            exact = Decimal(text)
        except InvalidOperation:
            raise DatasetError(f"{path}:{line}: column {key} is {text!r}, expected an integer") from None
        if not exact.is_finite() or exact != exact.to_integral_value():
            raise DatasetError(f"{path}:{line}: column {key} is {text!r}, expected an integer")
        return int(exact)
    try:
        value = float(text)
    except ValueError:
        raise DatasetError(f"{path}:{line}: column {key} is {text!r}, expected a number") from None
    if not math.isfinite(value):
        raise DatasetError(f"{path}:{line}: column {key} is {text!r}, expected a finite number")
    return value
