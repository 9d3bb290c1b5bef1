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
