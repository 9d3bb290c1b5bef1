"""CAN logs → Recording: the daemon's acceptance rules and time base."""

import gzip
import re
import subprocess
import sys

import can
import numpy as np
import pytest

from bms_node.can.codec import BmsCodec, Measurement, Truth
from bms_node.io.canlog import read_log, timestamp_index
from bms_node.recording import RecordingError


@pytest.fixture
def codec():
    return BmsCodec()


def write_log(path, frames):
    with can.CanutilsLogWriter(path, channel="vcan0") as writer:
        for k, frame in enumerate(frames):
            frame.timestamp = 1700000000.0 + 0.01 * k  # log timestamps are not the time base
            writer.on_message_received(frame)


def test_measurements_truth_and_time_from_counter(codec, tmp_path):
    frames = []
    for k in (0, 1, 2, 4, 5):  # sample 3 lost
        frames.append(codec.encode_measurement(Measurement(k, -1.0 * k, 3.2 + 0.001 * k)))
        frames.append(codec.encode_truth(Truth(k, 0.5 - 0.01 * k, 0.001 * k)))
    bad = frames[2]
    frames.insert(2, can.Message(arbitration_id=0x120, is_extended_id=False,
                                 data=bytes([bad.data[0] ^ 1]) + bytes(bad.data[1:])))
    frames.append(can.Message(arbitration_id=0x320, is_extended_id=False, data=bytes(8)))
    write_log(tmp_path / "run.log", frames)
    rec = read_log(tmp_path / "run.log", codec)
    np.testing.assert_allclose(rec.time_s, [0.0, 0.1, 0.2, 0.4, 0.5], atol=1e-12)
    np.testing.assert_allclose(rec.current_a, [0, -1, -2, -4, -5])
    np.testing.assert_allclose(rec.voltage_v, [3.2, 3.201, 3.202, 3.204, 3.205])
    np.testing.assert_allclose(rec.soc_true, [0.5, 0.49, 0.48, 0.46, 0.45], atol=1e-5)
    np.testing.assert_allclose(rec.up_true_v, [0, 0.001, 0.002, 0.004, 0.005], atol=1e-4)


def test_log_without_truth_has_no_soc_true(codec, tmp_path):
    write_log(tmp_path / "m.log", [codec.encode_measurement(Measurement(k, 1.0, 3.3))
                                   for k in range(3)])
    rec = read_log(tmp_path / "m.log", codec)
    assert len(rec) == 3 and rec.soc_true is None


def test_errors_name_the_file(codec, tmp_path):
    with pytest.raises(RecordingError, match="no such file"):
        read_log(tmp_path / "absent.log", codec)
    empty = tmp_path / "other.log"
    write_log(empty, [can.Message(arbitration_id=0x555, data=b"\x01")])
    with pytest.raises(RecordingError, match=r"other\.log: no valid PACK_Measurement"):
        read_log(empty, codec)
    garbage = tmp_path / "garbage.log"
    garbage.write_text("this is not a candump line\n")
    with pytest.raises(RecordingError, match=r"garbage\.log"):
        read_log(garbage, codec)


def test_evaluate_reads_candump_logs_by_suffix(codec, tmp_path):
    from bms_node.evaluation.inputs import load_recording

    write_log(tmp_path / "bus.log", [codec.encode_measurement(Measurement(k, 2.0, 3.3))
                                     for k in range(4)])
    rec = load_recording(tmp_path / "bus.log")
    np.testing.assert_allclose(rec.time_s, [0, 0.1, 0.2, 0.3], atol=1e-12)
    assert rec.source == str(tmp_path / "bus.log")


def test_log_cut_before_the_last_truth_frame_keeps_truth(codec, tmp_path):
    frames = []
    for k in range(3):
        frames.append(codec.encode_measurement(Measurement(k, 1.0, 3.3)))
        frames.append(codec.encode_truth(Truth(k, 0.5, 0.0)))
    write_log(tmp_path / "cut.log", frames[:-1])
    rec = read_log(tmp_path / "cut.log", codec)
    assert len(rec) == 2 and rec.soc_true is not None


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".trc", ".csv", ".log", ".asc.gz",
                                    ".blf.gz"])
def test_every_python_can_format_reads_like_candump(codec, tmp_path, suffix):
    """python-can's writers for each format; the recording is the candump log's."""
    from bms_node.evaluation.inputs import load_recording

    frames = []
    for k in (0, 1, 2, 4, 5):
        frames.append(codec.encode_measurement(Measurement(k, -0.5 * k, 3.25 + 0.001 * k)))
        frames.append(codec.encode_truth(Truth(k, 0.6 - 0.01 * k, 0.0)))
    write_log(tmp_path / "ref.log", frames)
    plain = tmp_path / f"run{suffix.removesuffix('.gz')}"
    with can.Logger(str(plain)) as writer:
        for frame in frames:
            writer.on_message_received(frame)
    if suffix.endswith(".gz"):  # python-can writes no .blf.gz, but reads it
        (tmp_path / f"run{suffix}").write_bytes(gzip.compress(plain.read_bytes()))
    ref, got = read_log(tmp_path / "ref.log", codec), load_recording(tmp_path / f"run{suffix}")
    for key in ("time_s", "current_a", "voltage_v", "soc_true"):
        np.testing.assert_array_equal(getattr(got, key), getattr(ref, key), err_msg=key)


@pytest.mark.parametrize(("stamps", "expected"), [
    ([0.0, 0.1, 0.2, 0.3], [0, 1, 2, 3]),  # regular
    ([0.0, 0.0, 0.0, 0.5, 0.5, 0.5], [0, 1, 2, 5, 6, 7]),  # bursts at one instant
    ([0.0, 1e-6, 2e-6, 0.3], [0, 1, 2, 3]),  # near-duplicates, then on time
    ([0.0, 0.1, 0.05, 0.3], [0, 1, 2, 3]),  # a timestamp going backward
    ([0.0, 0.1, 0.4, 0.5], [0, 1, 4, 5]),  # two samples lost
    ([0.0, 0.1, 0.24, 0.36], [0, 1, 2, 4]),  # 0.14 s late: on the clock; 0.36: 1 lost
])
def test_timestamp_index_sequences_bursts_and_keeps_gaps(stamps, expected):
    assert timestamp_index(stamps, 0.1, "x").tolist() == expected


def test_timestamp_gap_over_a_day_is_refused():
    with pytest.raises(RecordingError, match=r"x: measurement frame 2 at timestamp .*more "
                                             r"than 86400 s"):
        timestamp_index([0.0, 2e5], 0.1, "x")


def test_unreadable_blf_is_one_line(tmp_path):
    bad = tmp_path / "bad.blf"
    bad.write_bytes(b"LOGG" + bytes(200))
    with pytest.raises(RecordingError, match=r"bad\.blf: not a readable \.blf log"):
        read_log(bad)


def _python_can_log(path, frames):
    with can.Logger(str(path)) as writer:
        for k, frame in enumerate(frames):
            frame.timestamp = 1700000000.0 + 0.1 * k
            frame.channel = "vcan0"
            writer.on_message_received(frame)


@pytest.mark.parametrize(("suffix", "where"), [
    (".log", r"mid-line at byte \d+ of \d+"), (".asc", r"mid-line at byte \d+ of \d+"),
    (".trc", r"mid-line at byte \d+ of \d+"), (".csv", r"mid-line at byte \d+ of \d+"),
    (".blf", r"at byte \d+, where its header says it has \d+ bytes"),
    (".log.gz", r"at byte \d+, the end of the file, inside its stream"),
])
def test_a_log_cut_short_is_read_to_the_cut_with_a_warning(codec, tmp_path, caplog, suffix,
                                                           where):
    """Issue 23: a log cut at 60 % was scored without a word (or refused whole: .log,
    .csv, .gz); now the frames before the cut are read and one warning says where."""
    frames = [codec.encode_measurement(Measurement(k % 15, -1.0, 3.3)) for k in range(400)]
    full = tmp_path / f"full{suffix}"
    _python_can_log(full, frames)
    with caplog.at_level("WARNING", logger="bms_node"):
        assert len(read_log(full, codec)) == 400
    assert not caplog.records
    data = full.read_bytes()
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(data[:len(data) * 6 // 10 + 7])
    with caplog.at_level("WARNING", logger="bms_node"):
        rec = read_log(cut, codec)
    assert 100 < len(rec) < 400
    warnings = [r.getMessage() for r in caplog.records if r.name == "bms_node.io.canlog"]
    assert len(warnings) == 1, warnings
    assert re.match(rf"{re.escape(str(cut))}: truncated.* stops {where}", warnings[0]), warnings
    assert "scoring the" in warnings[0]


def test_evaluate_scores_a_cut_log_and_warns_on_stderr(codec, tmp_path):
    """The warning reaches the user of ``bms-node evaluate`` (exit 0, the table printed)."""
    frames = [codec.encode_measurement(Measurement(k % 15, -1.0, 3.3)) for k in range(300)]
    _python_can_log(tmp_path / "full.log", frames)
    data = (tmp_path / "full.log").read_bytes()
    (tmp_path / "cut.log").write_bytes(data[:len(data) // 2 + 5])
    proc = subprocess.run([sys.executable, "-m", "bms_node", "evaluate", "--config", "ekf-dpr",
                           str(tmp_path / "cut.log")], capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{tmp_path / 'cut.log'}: truncated"), lines
    assert "mid-line at byte" in lines[0] and "ekf-dpr" in proc.stdout
