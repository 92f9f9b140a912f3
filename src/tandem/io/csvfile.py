"""Numeric CSV files with a fixed header, as users write them (paths, poses, samples)."""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tandem.errors import InvalidInputError

FloatArray = NDArray[np.float64]


#: A number as a CSV file writes one: decimal digits 0-9, an optional point and exponent (nan and
#: inf too, which callers refuse with their own reasons); whitespace around it is allowed.
_NUMBER = re.compile(
    r"\s*[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|nan|inf|infinity)\s*\Z",
    re.IGNORECASE,
)


def read_numeric_csv(
    path: str | Path, header: Sequence[str], *, what: str, row_needs: str | None = None
) -> tuple[FloatArray, NDArray[np.int64]]:
    """Rows of numbers under exactly ``header``: (N, len(header)) values and their line numbers.

    ``nan`` is accepted (a tracker's "not visible"); callers decide what else is allowed. Blank
    lines are skipped; a row of empty fields (``,,,``: a spreadsheet's empty cells) reads as
    NaN, as missing values, not as no row. A missing file, another header, a short row or a
    non-number raises :class:`InvalidInputError` naming ``what``, the file and the line; so does
    a row with no values at all (empty or nan) where ``row_needs`` says what a row needs (e.g.
    ``"a waypoint needs x_mm, y_mm and z_mm"``).
    """
    p = Path(path)
    text = read_text_file(p, what)
    try:
        rows = list(csv.reader(text.splitlines()))
    except csv.Error as exc:  # e.g. a field over the csv module's 128 KiB limit: not such a file
        raise InvalidInputError(f"{what} {p} is not a CSV file of numbers: {exc}") from None
    expected = ",".join(header)
    if not any("".join(row).strip() for row in rows):  # nothing, or only blank lines
        raise InvalidInputError(f"{what} {p} is empty; expected the header {expected}")
    got = [h.strip() for h in rows[0]]
    if got != list(header):
        sep = next((c for c in (";", "\t", "|") if len(got) == 1 and c in got[0]), None)
        hint = (
            f" (the columns are separated by {sep!r}: tandem reads comma-separated files, with a "
            "decimal point)"
            if sep is not None
            else ""
        )
        raise InvalidInputError(f"{what} {p}: header must be {expected}; got {','.join(got)}{hint}")
    values: list[list[float]] = []
    lines: list[int] = []
    for lineno, row in enumerate(rows[1:], start=2):
        empty = all(not c.strip() for c in row)
        if empty and len(row) != len(header):  # a blank line (or blanks)
            continue
        if empty:  # every field empty: missing values (a tool not seen), which the caller judges
            row = ["nan"] * len(header)
        if len(row) != len(header):
            raise InvalidInputError(
                f"{what} {p} line {lineno}: expected {len(header)} values; got {len(row)}"
            )
        bad = next((i for i, c in enumerate(row) if not _NUMBER.match(c)), None)
        if bad is not None:  # (float() also takes 1_0 and other digits)
            shown = repr(row[bad]) if row[bad].strip() else "an empty field"
            raise InvalidInputError(
                f"{what} {p} line {lineno}: values must be numbers (digits 0-9, a point, an "
                f"exponent); {header[bad]} is {shown} (the line: {','.join(row)})"
            )
        numbers = [float(c) for c in row]
        if row_needs is not None and all(math.isnan(v) for v in numbers):
            raise InvalidInputError(
                f"{what} {p} line {lineno}: no values (empty fields or nan); {row_needs}: fill "
                "them in or delete the row"
            )
        values.append(numbers)
        lines.append(lineno)
    if not values:
        raise InvalidInputError(f"{what} {p} has a header but no rows")
    return np.array(values, dtype=np.float64), np.array(lines, dtype=np.int64)


def read_text_file(path: Path, what: str) -> str:
    """The text of a UTF-8 file (a byte-order mark, as Excel writes one, is dropped).

    A missing or unreadable file, and one that is not UTF-8 text (UTF-16, binary), raise
    :class:`InvalidInputError` saying so.
    """
    try:
        data = path.read_bytes()
    except IsADirectoryError:
        raise InvalidInputError(f"cannot read {what} {path}: it is a directory") from None
    except OSError as exc:
        raise InvalidInputError(f"cannot read {what} {path}: {exc.strerror}") from None
    if data[:2] in (b"\xff\xfe", b"\xfe\xff"):
        raise InvalidInputError(
            f"{what} {path} is UTF-16 text; save it as UTF-8 (in Excel: 'CSV UTF-8')"
        )
    if b"\x00" in data:
        raise InvalidInputError(f"{what} {path} is not a text file (it holds binary data)")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InvalidInputError(
            f"{what} {path} is not UTF-8 text (byte {exc.start}); save it as UTF-8"
        ) from None


def format_number(value: float) -> str:
    """A computed number for messages, to 10 µm in mm: ``12.35``, ``1e+308``, ``nan``."""
    if value != value or abs(value) == float("inf"):
        return str(value)
    return f"{value:.2f}" if abs(value) < 1e6 else f"{value:.3g}"


def format_value(value: float) -> str:
    """A value read from a file, for messages: as written (the shortest form that reads back).

    ``5.004``, ``80.00000001``, ``1e+308``, ``nan``: a message never rounds a value onto the
    bound it breaks (``5.004 s after 5.001 s``, not ``5.00 s after 5.00 s``).
    """
    return repr(float(value))


def write_numeric_csv(
    path: str | Path, header: Sequence[str], rows: FloatArray, fmt: str = "{:.6f}"
) -> None:
    """Write (N, len(header)) numbers under ``header``."""
    lines = [",".join(header)] + [",".join(fmt.format(v) for v in row) for row in np.asarray(rows)]
    Path(path).write_text("\n".join(lines) + "\n")


def lines_text(lines: NDArray[np.int64], shown: int = 5) -> str:
    """``line 3`` / ``lines 3, 5, 9`` / ``lines 3, 5, 9, 10, 11 and 4 more``."""
    head = ", ".join(str(int(n)) for n in lines[:shown])
    more = f" and {len(lines) - shown} more" if len(lines) > shown else ""
    return f"line{'s' if len(lines) > 1 else ''} {head}{more}"


def repeated_row(
    values: NDArray[np.float64], lines: NDArray[np.int64], source: str, measured: str
) -> str | None:
    """Why a row whose values all repeat an earlier row's is refused, or None when none does.

    Rows with a NaN are never repeats (a value not measured). A tracker's noise never gives the
    same ``measured`` (a pose, a tip) twice to every digit: a repeated row is a frozen tracker,
    or rows copied twice, and would count as a second measurement. ``source`` names the file.
    """
    seen: dict[bytes, int] = {}
    finite = np.all(np.isfinite(values), axis=1)
    for i in np.flatnonzero(finite):
        key = np.ascontiguousarray(values[i]).tobytes()
        if key in seen:
            return (
                f"{source}: line {int(lines[i])} repeats line {int(lines[seen[key]])} to every "
                f"digit: a tracker's noise never gives the same {measured} twice (a frozen "
                "tracker, or rows copied twice?); it would count as a second measurement: "
                "remove the repeats"
            )
        seen[key] = int(i)
    return None
