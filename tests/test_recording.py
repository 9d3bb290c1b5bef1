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
