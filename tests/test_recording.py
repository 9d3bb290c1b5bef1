"""Recording CSVs: plain and gzip-compressed, and one-line errors that name the file."""

import gzip

import numpy as np
import pytest

from bms_node.recording import Recording, RecordingError, read_csv, write_csv


@pytest.fixture
def recording():
    t = np.arange(0.0, 5.0, 0.5)
    return Recording(t, -np.ones(len(t)), 3.3 - 0.01 * t, np.linspace(1, 0.9, len(t)))


def test_csv_gz_reads_like_csv(tmp_path, recording):
    write_csv(recording, tmp_path / "r.csv")
    (tmp_path / "r.csv.gz").write_bytes(gzip.compress((tmp_path / "r.csv").read_bytes()))
    plain, packed = read_csv(tmp_path / "r.csv"), read_csv(tmp_path / "r.csv.gz")
    for name in ("time_s", "current_a", "voltage_v", "soc_true"):
        np.testing.assert_array_equal(getattr(packed, name), getattr(plain, name))
    assert packed.source.endswith("r.csv.gz")


@pytest.mark.parametrize(("name", "content", "message"), [
    ("bad.csv.gz", b"not gzip at all", "bad.csv.gz: cannot read"),
    ("cut.csv.gz", gzip.compress(b"time_s,current_a,voltage_v\n0,1,3.3\n1,1,3.3\n")[:-12],
     "cut.csv.gz: cannot read"),
    ("text.csv", b"time_s,current_a,voltage_v\n0,1,3.3\n1,x,3.3\n",
     "text.csv: row 3, column 'current_a': not a number: 'x'"),
    ("nan.csv", b"time_s,current_a,voltage_v\n0,1,3.3\n1,1,nan\n",
     "nan.csv: row 3, column 'voltage_v': nan"),
    ("short.csv", b"time_s,current_a\n0,1\n", "short.csv: missing column 'voltage_v'"),
])
def test_read_errors_are_one_line_naming_the_file(tmp_path, name, content, message):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(RecordingError) as info:
        read_csv(tmp_path / name)
    text = str(info.value)
    assert message in text and "\n" not in text, text


HEADER = b"time_s,current_a,voltage_v,soc_true\n"
ROWS = b"0,-1,3.3,0.5\n0.1,-1,3.3,0.5\n"


@pytest.mark.parametrize(("name", "content", "words"), [
    ("header.csv", HEADER, "header only, no data rows"),
    ("latin1.csv", HEADER + b"0,-1,3.3,0.5\n0.1,-1,3.3,0.5 \xb5\n", "not UTF-8 text"),
    ("long.csv", HEADER + b"0," + b"1" * (2 << 20) + b"\n", "longer than 1048576 characters"),
    ("huge.csv", HEADER + b"0,1e308,3.3,0.5\n", "column 'current_a': 1e+308 outside"),
    ("t300.csv", HEADER + b"0,-1,3.3,0.5\n1e300,-1,3.3,0.5\n", "'time_s': 1e+300 outside"),
    ("step.csv", HEADER + b"0,-1,3.3,0.5\n5e9,-1,3.3,0.5\n", "row 3, column 'time_s': "
     "time step 5e+09 s, more than 86400 s"),
    ("soc.csv", HEADER + b"0,-1,3.3,1.5\n", "column 'soc_true': 1.5 outside [-0.01, 1.01]"),
    ("neg.csv", HEADER + b"0,-1,-3.3,0.5\n", "column 'voltage_v': -3.3 outside"),
    ("dup.csv", b"time_s,current_a,voltage_v,current_a\n0,1,3.3,2\n",
     "column 'current_a' appears twice"),
    ("dir.csv", None, "is a directory, not a recording file"),
])
def test_hostile_csvs_are_one_line_errors(tmp_path, name, content, words):
    path = tmp_path / name
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)
    with pytest.raises(RecordingError) as info:
        read_csv(path)
    text = str(info.value)
    assert text.startswith(str(path)) and words in text and "\n" not in text


def test_a_utf8_bom_is_not_part_of_the_header(tmp_path):
    (tmp_path / "bom.csv").write_bytes(b"\xef\xbb\xbf" + HEADER + ROWS)
    (tmp_path / "bom.csv.gz").write_bytes(gzip.compress(b"\xef\xbb\xbf" + HEADER + ROWS))
    for name in ("bom.csv", "bom.csv.gz"):
        rec = read_csv(tmp_path / name)
        np.testing.assert_array_equal(rec.time_s, [0.0, 0.1])


# -- streamed, bounded, strict (issue 23) ---------------------------------------------------

@pytest.mark.parametrize(("cell", "shown"), [
    ("3_3", "'3_3'"),  # Python's float reads 33
    ("\u0663.\u0663", "'\u0663.\u0663'"),  # Arabic-Indic digits: float reads 3.3
    ("0x10", "'0x10'"), ("3.3.3", "'3.3.3'"), ("", "''"),
])
def test_numbers_are_strict_decimals(tmp_path, cell, shown):
    path = tmp_path / "strict.csv"
    path.write_text(f"time_s,current_a,voltage_v\n0,-1,3.3\n0.1,-1,{cell}\n", encoding="utf-8")
    with pytest.raises(RecordingError, match=rf"strict\.csv: row 3, column 'voltage_v': not a "
                                             rf"number: {shown}$"):
        read_csv(path)


@pytest.mark.parametrize(("cell", "words"), [("1e400", "inf"), ("-inf", "-inf"),
                                             ("infinity", "inf")])
def test_non_finite_numbers_are_refused(tmp_path, cell, words):
    path = tmp_path / "inf.csv"
    path.write_text(f"time_s,current_a,voltage_v\n0,-1,3.3\n0.1,{cell},3.3\n")
    with pytest.raises(RecordingError, match=rf"row 3, column 'current_a': {words}$"):
        read_csv(path)


def test_blank_rows_trailing_are_dropped_inside_refused(tmp_path):
    path = tmp_path / "blank.csv"
    path.write_bytes(HEADER + ROWS + b"\n  \n\n")
    assert len(read_csv(path)) == 2
    path.write_bytes(HEADER + ROWS + b"\n0.2,-1,3.3,0.5\n")
    with pytest.raises(RecordingError, match=r"blank\.csv: row 4: a blank row between data"):
        read_csv(path)


def _rows(n: int, start: int = 0) -> bytes:
    return "".join(f"{0.1 * k:.1f},-1.5,{3.3 + 1e-5 * k:.5f},0.5,seg{k % 3}\n"
                   for k in range(start, start + n)).encode()


def test_chunks_join_seamlessly_and_errors_name_the_row(tmp_path, monkeypatch):
    """With 7-row chunks: 30 rows read as one; a bad value, a time step and a time going
    back across chunk boundaries are named at their row."""
    from bms_node import recording

    monkeypatch.setattr(recording, "CHUNK_ROWS", 7)
    header = b"time_s,current_a,voltage_v,soc_true,segment\n"
    path = tmp_path / "chunks.csv"
    path.write_bytes(header + _rows(30))
    rec = read_csv(path)
    np.testing.assert_allclose(rec.time_s, 0.1 * np.arange(30), atol=1e-12)
    np.testing.assert_allclose(rec.voltage_v, 3.3 + 1e-5 * np.arange(30), atol=1e-12)
    assert list(rec.segment) == [f"seg{k % 3}" for k in range(30)]
    assert len({id(s) for s in rec.segment}) == 3  # one object per label
    path.write_bytes(header + _rows(14) + b"1.4,-1.5,x,0.5,a\n")  # row 16: chunk 3's first
    with pytest.raises(RecordingError, match=r"row 16, column 'voltage_v': not a number: 'x'"):
        read_csv(path)
    path.write_bytes(header + _rows(7) + b"90000,-1.5,3.3,0.5,a\n")  # row 9: step over a day
    with pytest.raises(RecordingError,
                       match=r"row 9, column 'time_s': time step 89999.4 s, more than 86400 s"):
        read_csv(path)
    path.write_bytes(header + _rows(7) + b"0.5,-1.5,3.3,0.5,a\n")  # row 9: back in time
    with pytest.raises(RecordingError, match=r"time_s not strictly increasing at row 9 "):
        read_csv(path)


def test_memory_is_the_arrays_not_the_text(tmp_path):
    """400 000 rows (4 numeric columns: 12.8 MB as float64): the read allocates at most
    twice that at its peak (main bbd2446 held every row as a list of strings: 10 M rows
    were 3.4-4.0 GB; measured here about 1.1x)."""
    import tracemalloc

    n = 400_000
    path = tmp_path / "long.csv"
    k = np.arange(n)
    with path.open("w") as fh:
        fh.write("time_s,current_a,voltage_v,soc_true\n")
        fh.writelines(f"{0.1 * i:.1f},-1.5,3.3,{0.9 - 1e-7 * i:.7f}\n" for i in k)
    tracemalloc.start()
    try:
        rec = read_csv(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(rec) == n and rec.soc_true is not None
    assert peak <= 2 * 4 * 8 * n, peak
