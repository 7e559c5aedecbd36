"""The catalogue file's compiled parse (startrack.catalog_parse) against numpy.loadtxt, bit for bit."""

import numpy as np
import pytest

from startrack.catalog import HIP2_COLUMNS, _parse_hip2, catalog_source_path
from startrack.catalog_parse import read_columns


def _write(tmp_path, text: str, name="t.dat"):
    path = tmp_path / name
    path.write_bytes(text.encode())
    return path


def _same_bits(a, b) -> bool:
    return a.shape == b.shape and a.tobytes() == b.tobytes()


def test_hipparcos_file_parses_to_loadtxts_values():
    path = catalog_source_path()
    got = read_columns(path, HIP2_COLUMNS)
    want = np.loadtxt(path, usecols=HIP2_COLUMNS, dtype=float)
    assert got is not None and got.shape == (117_955, 7)
    assert _same_bits(got, want)


def test_plain_decimals_are_correctly_rounded(tmp_path):
    """Signs, negative zero, leading zeros, a bare point, 2**53 - 1, 22 fraction digits, and random decimals
    of up to 15 significant digits: loadtxt's doubles (strtod's), bit for bit."""
    fields = [
        "0",
        "-0",
        "-0.000",
        "+1.5",
        "007.250",
        "5.",
        ".5",
        "-.125",
        "12345678901234.5",
        "-0.000000000000000000000",
    ]
    fields += ["9007199254740991", "0.0000000000000001234567", "0.0000000000000000000001", "000000000000000000000042"]
    rng = np.random.default_rng(3)
    lines = []
    for _ in range(2000):
        digits = int(rng.integers(1, 16))  # below 2**53 whatever the digits
        point = int(rng.integers(0, digits + 1))
        m = "".join(rng.choice(list("0123456789"), digits))
        text = m if point == 0 else m[: digits - point] + "." + m[digits - point :]
        lines.append(f"{'-' if rng.random() < 0.5 else ''}{text} {rng.integers(0, 10**6)}")
    for name, text, cols in (
        ("edge", " ".join(fields), list(range(len(fields)))),
        ("random", "\n".join(lines), [0, 1]),
    ):
        path = _write(tmp_path, text, name)
        got = read_columns(path, cols)
        want = np.loadtxt(path, usecols=cols, dtype=float, ndmin=2)
        assert got is not None and _same_bits(got, want)


def test_layout_whitespace_blank_lines_and_extra_fields(tmp_path):
    text = "  1   2.5  x  -3\r\n\n\t4\t5.25 yy 6 7 8\n   \n9 10 z 11"  # CRLF, tabs, blank lines, no final newline
    path = _write(tmp_path, text)
    got = read_columns(path, [0, 1, 3])
    np.testing.assert_array_equal(got, [[1, 2.5, -3], [4, 5.25, 6], [9, 10, 11]])
    assert read_columns(_write(tmp_path, "", "empty.dat"), [0]).shape == (0, 1)


@pytest.mark.parametrize(
    "field",
    ["1e5", "nan", "inf", "123456789012345678", "9007199254740993", "0.12345678901234567890123", "1.2.3", "-", "."],
)
def test_what_it_does_not_take_is_left_to_loadtxt(tmp_path, field):
    """An exponent, nan or inf, digits above 2**53 (as an integer), 23 fraction digits or not a number: None
    (the catalogue parse then falls back to loadtxt)."""
    path = _write(tmp_path, f"1 2\n3 {field}\n")
    assert read_columns(path, [0, 1]) is None
    assert read_columns(path, [0]) is not None  # the field not wanted: not read


def test_a_line_with_too_few_fields_is_left_to_loadtxt(tmp_path):
    path = _write(tmp_path, "1 2 3\n4 5\n")
    assert read_columns(path, [0, 2]) is None
    with pytest.raises(ValueError, match="ascending"):
        read_columns(path, [2, 0])
    with pytest.raises(ValueError, match="ascending"):
        read_columns(path, [])


def test_catalogue_parse_falls_back_to_loadtxt(tmp_path):
    row = ["0"] * 27
    row[0], row[4], row[5], row[7], row[8], row[19], row[23] = "7", "1.5e-1", "0.25", "1", "-2", "5.5", "0.5"
    path = _write(tmp_path, " ".join(row) + "\n" + " ".join(row).replace("1.5e-1", "0.3") + "\n")
    assert read_columns(path, HIP2_COLUMNS) is None  # an exponent
    got = _parse_hip2(path)
    np.testing.assert_array_equal(got["ra_rad"], [0.15, 0.3])
    np.testing.assert_array_equal(got["hip"], [7, 7])
    assert got["hip"].dtype == np.int64
