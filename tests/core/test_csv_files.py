"""CSV cells a spreadsheet would run as formulas are neutralised on write and restored on read."""

import csv
import itertools

import numpy as np
import pytest

from bayes_rmab.core.csv_files import FORMULA_TRIGGERS, read_cell, spreadsheet_safe, write_csv

TEXTS = ["B0001", "low", "adherent", "", " ", "'", "''", "'x", "x'", "a=b", "1+1", "' =x", "  -x", "=", "-", "+", "@"]
TEXTS += [trigger + rest for trigger in FORMULA_TRIGGERS for rest in ("", "x", 'HYPERLINK("http://x")', "'", "1+2")]
TEXTS += ["'" + text for text in list(TEXTS)] + [" " + trigger + "x" for trigger in FORMULA_TRIGGERS]
NUMBERS = ["-0.25", "+3", "-1e-05", "1E+10", "-.5", "7.", "0", "-inf", "nan", "+91"]


@pytest.mark.parametrize("trigger", FORMULA_TRIGGERS)
def test_a_cell_starting_a_formula_gets_a_quote(trigger):
    text = trigger + 'HYPERLINK("http://x")'
    assert spreadsheet_safe(text) == "'" + text
    assert spreadsheet_safe("  " + text) == "'  " + text  # spaces a spreadsheet may trim first


def test_other_text_and_numbers_are_unchanged():
    for text in ["B0001", "non-adherent", "a=b", "1+1", ""] + NUMBERS:
        assert spreadsheet_safe(text) == text
    for text in ["-1+1", "-5 ", "-1_000", "+91 98765 43210", "-x"]:  # not a plain number: could be a formula
        assert spreadsheet_safe(text) == "'" + text


@pytest.mark.parametrize("text", TEXTS + NUMBERS)
def test_read_cell_restores_every_text(text):
    assert read_cell(spreadsheet_safe(text)) == text


def test_no_written_cell_starts_a_formula():
    for text in TEXTS:
        cell = spreadsheet_safe(text)
        assert cell.lstrip(" ")[:1] not in FORMULA_TRIGGERS or cell in NUMBERS


def test_a_typed_spreadsheet_quote_is_read_as_text_marker():
    assert read_cell("'=x") == "=x" and read_cell("''x") == "'x"
    assert read_cell("'x") == "'x" and read_cell("x'") == "x'"  # a quote before anything else is the text's own


def test_write_csv_cells(tmp_path):
    path = tmp_path / "t.csv"
    rows = [["=x", -0.5, 3, np.int64(-2), True, np.float32(0.25), None, float("nan"), "-0.125", "\t@y"]]
    write_csv(path, ["=id", "a", "b", "c", "d", "e", "f", "g", "h", "i"], rows, float_format="%.3g")
    with open(path, newline="", encoding="utf-8") as handle:
        header, row = list(csv.reader(handle))
    assert header[0] == "'=id"
    assert row == ["'=x", "-0.5", "3", "-2", "True", "0.25", "", "", "-0.125", "'\t@y"]
    assert path.read_bytes().endswith(b"'\t@y\r\n")  # RFC 4180 line ends
    with pytest.raises(FileExistsError):
        write_csv(path, ["a"], [])
    write_csv(path, ["a"], [], overwrite=True)
    assert path.read_bytes() == b"a\r\n"


def test_round_trip_through_the_csv_module(tmp_path):
    """Every text, quoted or not by the csv module, reads back through read_cell as written."""
    path = tmp_path / "t.csv"
    texts = [text for text in TEXTS if text.strip() == text or text.startswith("'")]  # ingest strips fields
    write_csv(path, ["text"], ([text] for text in texts))
    with open(path, newline="", encoding="utf-8") as handle:
        read = [read_cell(row[0]) for row in itertools.islice(csv.reader(handle), 1, None)]
    assert read == texts
