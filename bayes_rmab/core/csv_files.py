"""CSV files that a spreadsheet opens safely, and read back to the same text.

Health partners open the program's CSV files (``plan.csv``, ``report.csv``, the demo's logs) in Excel or
LibreOffice, and their text cells come from the programme's own files: beneficiary ids, risk-group and
state names.  A cell that starts with ``=``, ``+``, ``-``, ``@``, a tab or a carriage return is run as a
formula when the file is opened (OWASP's "CSV injection").  `write_csv`, the one writer of every CSV the
program makes, passes each text cell through `spreadsheet_safe`, which does what OWASP recommends: such
a cell gets a leading single quote (``'=HYPERLINK(...)``), which spreadsheets show as text.  Numbers are
never changed: a number written by the program, or a text cell that is a plain number (``-0.25``,
``+91``), is not a formula.  A cell that itself starts with a quote gets one more, so nothing is
ambiguous.

`read_cell` undoes it, and ``ingest`` reads every field of its CSV inputs through it: a leading quote
followed by a trigger or by another quote (after any spaces) is dropped, which is also what a
spreadsheet does with a typed ``'=x``.  So the ids of a file the program wrote (the demo's logs) come
back exactly: ``read_cell(spreadsheet_safe(text)) == text`` for every text.
"""

from __future__ import annotations

import csv
import math
import os
import re
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pandas as pd

from bayes_rmab.core.files import atomic_path

__all__ = ["FORMULA_TRIGGERS", "read_cell", "spreadsheet_safe", "write_csv"]

# first characters that make a spreadsheet read a cell as a formula (OWASP, "CSV Injection")
FORMULA_TRIGGERS = ("=", "+", "-", "@", "\t", "\r")
_QUOTE = "'"
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|[+-]?(inf|nan)", re.IGNORECASE)


def _needs_quote(text: str) -> bool:
    # spaces before the trigger: some spreadsheets trim them on import
    first = text.lstrip(" ")[:1]
    return first in FORMULA_TRIGGERS or first == _QUOTE


def spreadsheet_safe(text: str) -> str:
    """``text`` as a cell no spreadsheet runs as a formula: a leading ``'`` when it would start one."""
    text = str(text)
    if _needs_quote(text) and not _NUMBER.fullmatch(text):
        return _QUOTE + text
    return text


def read_cell(text: str) -> str:
    """The text `spreadsheet_safe` was given: one leading ``'`` dropped when a trigger or a ``'`` follows."""
    if text[:1] == _QUOTE and _needs_quote(text[1:]):
        return text[1:]
    return text


def write_csv(
    path: str | os.PathLike,
    header: Sequence[str],
    rows: Iterable[Sequence],
    *,
    overwrite: bool = False,
    float_format: str | None = None,
) -> Path:
    """Write a CSV file atomically, every text cell through `spreadsheet_safe`; returns the path.

    Parameters
    ----------
    path : the file; an existing one is a ``FileExistsError`` unless ``overwrite``
    header : the column names
    rows : sequences of cells: ``str`` (neutralised), numbers (``float_format``, e.g. ``"%.7g"``, or
        ``str``; NaN and None are empty), ``bool`` (``True``/``False``)
    """
    path = Path(path)
    with atomic_path(path, overwrite=overwrite) as temporary:
        with open(temporary, "w", newline="", encoding="utf-8") as handle:
            # "\r\n" (RFC 4180): the csv module then also quotes a cell holding a lone "\r", which with
            # pandas' "\n" would end the row
            writer = csv.writer(handle, lineterminator="\r\n")
            writer.writerow([spreadsheet_safe(name) for name in header])
            for row in rows:
                writer.writerow([_cell(value, float_format) for value in row])
    return path


def _cell(value, float_format: str | None) -> str:
    kind = type(value)  # the common cells first, by exact type: a report's 1.2 million at N = 100,000 (issue 23)
    if kind is float:
        return "" if math.isnan(value) else float_format % value if float_format else str(value)
    if kind is str:
        return spreadsheet_safe(value)
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if math.isnan(value):
            return ""
        return float_format % value if float_format else str(value)
    if isinstance(value, str):
        return spreadsheet_safe(value)
    if pd.api.types.is_scalar(value) and pd.isna(value):  # pandas' NA and NaT
        return ""
    return spreadsheet_safe(str(value))
