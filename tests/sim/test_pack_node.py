"""bms-sim's PackNode on python-can's virtual bus: frames, counters, schedule, inputs."""

import logging
import time
import uuid

import can
import numpy as np
import pytest

from bms_node import __version__
from bms_node.can.codec import BmsCodec
from bms_node.recording import RecordingError
from sim.node import PARK_S, PackNode, load_samples, main
from sim.scenario import make_recording


def test_sends_measurement_then_truth_per_sample_on_schedule():
    channel = f"sim-{uuid.uuid4().hex[:8]}"
    tx, rx = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual",
                                                                     channel=channel)
    codec = BmsCodec()
    rec = make_recording("udds", seed=2).slice(0, 40)
    try:
        start = time.monotonic()
        sent = PackNode(tx, codec, rec, time_scale=20).play()
        elapsed = time.monotonic() - start
        frames = []
        while (f := rx.recv(0.05)) is not None:
            frames.append(f)
    finally:
        tx.shutdown()
        rx.shutdown()
    assert sent == 40
    assert elapsed == pytest.approx(39 * 0.1 / 20, abs=0.05)  # absolute deadlines, no drift
    assert [f.arbitration_id for f in frames] == [0x120, 0x7A0] * 40
    meas = [codec.decode_measurement(f) for f in frames[::2]]
    truth = [codec.decode_truth(f) for f in frames[1::2]]
    assert [m.counter for m in meas] == [k % 15 for k in range(40)]
    assert [t.counter for t in truth] == [k % 15 for k in range(40)]
    np.testing.assert_allclose([m.current_a for m in meas], rec.current_a, atol=5e-4)
    np.testing.assert_allclose([m.voltage_v for m in meas], rec.voltage_v, atol=5e-4)
    np.testing.assert_allclose([t.soc for t in truth], rec.soc_true, atol=6e-6)


def test_stop_ends_playing_early():
    bus = can.Bus(interface="virtual", channel=f"sim-{uuid.uuid4().hex[:8]}")
    node = PackNode(bus, BmsCodec(), make_recording("udds").slice(0, 100), time_scale=1)
    node.stop()
    try:
        assert node.play() == 0
    finally:
        bus.shutdown()


def test_csv_inputs(tmp_path):
    profile = tmp_path / "current.csv"
    profile.write_text("time_s,current_a\n" + "".join(f"{k / 10:.1f},-8.0\n"
                                                      for k in range(50)))
    rec = load_samples(str(profile), soc0=0.5, seed=0, noise=False, park_s=0.0)
    assert len(rec) == 50 and rec.soc_true[-1] < 0.5  # simulated: 8 A discharge
    parked = load_samples(str(profile), soc0=0.5, seed=0, noise=False)  # default park
    assert len(parked) == 50 + round(10 * PARK_S)
    assert np.all(parked.current_a[50:] == 0.0) and parked.soc_true[-1] == rec.soc_true[-1]
    assert load_samples("rest", 0.5, 0, False, park_s=2.5).time_s.shape == (6025,)
    recorded = tmp_path / "recorded.csv"
    recorded.write_text("time_s,current_a,voltage_v\n0.0,1.0,3.3\n0.1,1.0,3.31\n")
    rec = load_samples(str(recorded), soc0=None, seed=0, noise=True)
    assert list(rec.voltage_v) == [3.3, 3.31] and rec.soc_true is None  # sent as recorded
    with pytest.raises(RecordingError, match=r"recorded\.csv: a recording .* --park-s 5"):
        load_samples(str(recorded), None, 0, True, park_s=5.0)
    slow = tmp_path / "slow.csv"
    slow.write_text("time_s,current_a\n0,1\n1,1\n")
    with pytest.raises(RecordingError, match=r"slow\.csv: row 3: time step 1\.0000 s"):
        load_samples(str(slow), None, 0, True)


@pytest.fixture
def restore_logging():
    """``bms-sim`` configures the bms_node logger; undo it for the other tests."""
    logger = logging.getLogger("bms_node")
    saved = logger.handlers[:], logger.level, logger.propagate
    yield
    logger.handlers[:], logger.level, logger.propagate = saved


def test_bad_arguments_exit_2_before_touching_the_bus(capsys, restore_logging):
    assert main(["--profile", "nope", "--interface", "virtual"]) == 2
    assert "unknown profile 'nope'" in capsys.readouterr().err
    assert main(["--time-scale", "0", "--interface", "virtual"]) == 2
    assert main(["--park-s", "-1", "--interface", "virtual"]) == 2
    assert "--park-s must be finite and >= 0, got -1" in capsys.readouterr().err


def test_version(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out == f"bms-sim {__version__}\n"
