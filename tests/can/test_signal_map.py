"""Signal map: a foreign DBC's frame → one cell's sample; validation; the daemon's input."""

from __future__ import annotations

from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from kernels import kernel

from bms_node.can import e2e
from bms_node.can.codec import BmsCodec, FrameError, Measurement
from bms_node.can.signal_map import MappedInput, SignalMapError, from_dict, load_signal_map
from bms_node.cli import main
from bms_node.io.canlog import read_log
from bms_node.service.config import NodeConfig, TimingConfig
from bms_node.service.daemon import input_decoder
from bms_node.service.node import Node

DATA_ID = 0x5A1
DBC = """VERSION ""

NS_ :
	BA_DEF_
	BA_
	BA_DEF_DEF_

BS_:

BU_: BATT

BO_ 420 Pack: 8 BATT
 SG_ Pack_CRC : 0|8@1+ (1,0) [0|255] "" Vector__XXX
 SG_ Pack_Alive : 8|4@1+ (1,0) [0|14] "" Vector__XXX
 SG_ I_Pack : 16|24@1- (0.001,0) [-8388.608|8388.607] "A" Vector__XXX
 SG_ U_Pack : 40|24@1+ (1,0) [0|16777215] "mV" Vector__XXX

BO_ 2147484721 Ext: 8 BATT
 SG_ I : 0|16@1- (0.1,0) [-3276.8|3276.7] "A" Vector__XXX
 SG_ U : 16|16@1+ (0.001,0) [0|65.535] "V" Vector__XXX

BO_ 421 Slow: 8 BATT
 SG_ I : 0|16@1- (0.1,0) [-3276.8|3276.7] "A" Vector__XXX
 SG_ U : 16|16@1+ (0.001,0) [0|65.535] "V" Vector__XXX

BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_DEF_ BO_ "E2EDataID" INT 0 65535;
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_DEF_DEF_ "E2EDataID" 0;
BA_ "GenMsgCycleTime" BO_ 420 100;
BA_ "GenMsgCycleTime" BO_ 2147484721 100;
BA_ "GenMsgCycleTime" BO_ 421 1000;
BA_ "E2EDataID" BO_ 420 1441;
"""
MAP = {"message": "Pack", "current": "I_Pack", "current_sign": "charge-positive",
       "pack_voltage": "U_Pack", "series": 2, "parallel": 3, "e2e": True}


@pytest.fixture
def dbc(tmp_path) -> Path:
    path = tmp_path / "pack.dbc"
    path.write_text(DBC)
    return path


def pack_frame(dbc: Path, counter: int, current_a: float, voltage_v: float) -> can.Message:
    """A Pack frame with the pack's values (A, V), E2E protected."""
    msg = cantools.database.load_file(str(dbc)).get_message_by_name("Pack")
    data = bytearray(msg.encode({"Pack_CRC": 0, "Pack_Alive": 0, "I_Pack": current_a,
                                 "U_Pack": round(1000 * voltage_v)}))
    e2e.protect(data, DATA_ID, counter)
    return can.Message(arbitration_id=msg.frame_id, is_extended_id=False, data=data)


def test_pack_values_become_one_cells(dbc):
    decoder = MappedInput(from_dict(MAP), dbc)
    assert decoder.sample_period_s == 0.1 and decoder.has_counter
    m = decoder.decode_measurement(pack_frame(dbc, 4, -30.0, 6.6))
    assert m == Measurement(4, pytest.approx(-10.0), pytest.approx(3.3))
    flipped = MappedInput(from_dict({**MAP, "current_sign": "discharge-positive"}), dbc)
    assert flipped.decode_measurement(pack_frame(dbc, 0, -30.0, 6.6)).current_a == (
        pytest.approx(10.0))
    cell = {k: v for k, v in MAP.items() if k not in ("pack_voltage", "series")}
    cell_v = MappedInput(from_dict({**cell, "cell_voltage": "U_Pack"}), dbc)
    assert cell_v.decode_measurement(pack_frame(dbc, 0, 3.0, 3.3)).voltage_v == (
        pytest.approx(3.3))


def test_e2e_crc_and_counter_15_are_rejected(dbc):
    decoder = MappedInput(from_dict(MAP), dbc)
    frame = pack_frame(dbc, 2, 1.0, 6.6)
    frame.data[3] ^= 0x10
    with pytest.raises(FrameError) as info:
        decoder.decode_measurement(frame)
    assert info.value.reason == "crc"
    bad = pack_frame(dbc, 0, 1.0, 6.6)
    bad.data[1] |= 0x0F
    bad.data[0] = e2e.crc(bad.data, DATA_ID)
    with pytest.raises(FrameError) as info:
        decoder.decode_measurement(bad)
    assert info.value.reason == "counter"


def test_e2e_log_is_sequenced_by_the_counter_not_the_timestamps(dbc, tmp_path):
    frames = [pack_frame(dbc, k, 3.0, 6.6 + 0.002 * k) for k in (0, 1, 3, 4)]  # 2 lost
    frames.insert(2, pack_frame(dbc, 2, 3.0, 6.6))
    frames[2].data[5] ^= 1  # ... and this one's CRC broken
    for frame in frames:
        frame.timestamp = 100.0  # one burst: the counter alone gives time
    with can.Logger(str(tmp_path / "e2e.asc")) as writer:
        for frame in frames:
            writer.on_message_received(frame)
    rec = read_log(tmp_path / "e2e.asc", decoder=MappedInput(from_dict(MAP), dbc))
    np.testing.assert_allclose(rec.time_s, [0.0, 0.1, 0.3, 0.4], atol=1e-12)
    np.testing.assert_allclose(rec.voltage_v, [3.3, 3.301, 3.303, 3.304])


def test_foreign_limits_are_per_cell(dbc, tmp_path):
    """A pack of 2 × 3.3 V is in the per-cell limits; forgetting series is not."""
    frame = pack_frame(dbc, 0, 3.0, 6.6)
    with can.Logger(str(tmp_path / "one.blf")) as writer:
        writer.on_message_received(frame)
    assert len(read_log(tmp_path / "one.blf", decoder=MappedInput(from_dict(MAP), dbc))) == 1
    wrong = MappedInput(from_dict({**MAP, "series": 1}), dbc)
    with pytest.raises(ValueError, match=r"one\.blf: no valid Pack frame \(0x1A4\); rejected: "
                                         r"\{'range': 1\}; first: .*voltage 6\.6\d* V "
                                         r"outside .*one cell's"):
        read_log(tmp_path / "one.blf", decoder=wrong)


BAD_MAPS = {
    "unknown key": ({**MAP, "serie": 2}, "serie", "unknown key"),
    "no message": ({k: v for k, v in MAP.items() if k != "message"}, "message", "missing"),
    "both voltages": ({**MAP, "cell_voltage": "U_Pack"}, "pack_voltage", "exactly one"),
    "series with cell voltage": (
        {**{k: v for k, v in MAP.items() if k != "pack_voltage"}, "cell_voltage": "U_Pack"},
        "series", "pack_voltage only"),
    "sign": ({**MAP, "current_sign": "positive"}, "current_sign", "charge-positive"),
    "series 0": ({**MAP, "series": 0}, "series", "1..1000"),
    "parallel 2.5": ({**MAP, "parallel": 2.5}, "parallel", "whole number"),
    "e2e maybe": ({**MAP, "e2e": "maybe"}, "e2e", "true or false"),
    "data id without e2e": ({**MAP, "e2e": False, "e2e_data_id": 5}, "e2e_data_id",
                            "needs e2e: true"),
    "period 0": ({**MAP, "sample_period_s": 0}, "sample_period_s", "[0.001, 60]"),
    "unit": ({**MAP, "current_unit": "kA"}, "current_unit", "A, mA"),
    "no such message": ({**MAP, "message": "Nope"}, "message", "Nope is not in"),
    "no such signal": ({**MAP, "current": "I_Batt"}, "current", "signal I_Batt is not in "
                       "message Pack"),
    "no unit": ({**MAP, "message": "Slow", "current": "I", "pack_voltage": "U",
                 "e2e": False, "voltage_unit": "mV", "current_unit": None}, "current_unit",
                None),
    "no e2e data id": ({**MAP, "message": "Slow", "current": "I", "pack_voltage": "U"},
                       "e2e_data_id", "no integer E2EDataID"),
}


@pytest.mark.parametrize("case", BAD_MAPS)
def test_bad_map_is_one_line_naming_file_and_key_exit_78(dbc, tmp_path, capsys, case):
    data, key, words = BAD_MAPS[case]
    if case == "no unit":  # a signal without a unit in the DBC and no override
        dbc.write_text(DBC.replace('[-3276.8|3276.7] "A"', '[-3276.8|3276.7] ""'))
        data = {k: v for k, v in data.items() if v is not None}
        words = "has unit 'none'"
    path = tmp_path / "map.yaml"
    path.write_text("\n".join(f"{k}: {v}" for k, v in data.items()) + "\n")
    (tmp_path / "x.log").write_text("(0.0) can0 1A4#0000000000000000\n")
    assert main(["evaluate", "--signal-map", str(path), "--dbc", str(dbc),
                 str(tmp_path / "x.log"), "--config", "ekf-dpr"]) == 78
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert f"{path}: key {key!r}" in err and words in err, err


def test_map_file_problems(tmp_path):
    with pytest.raises(SignalMapError, match=r"absent\.yaml: no such file"):
        load_signal_map(tmp_path / "absent.yaml")
    (tmp_path / "list.yaml").write_text("- a\n")
    with pytest.raises(SignalMapError, match=r"list\.yaml: key '<top level>': expected a "
                                             "mapping"):
        load_signal_map(tmp_path / "list.yaml")
    (tmp_path / "bad.yaml").write_text("message: [\n")
    with pytest.raises(SignalMapError, match=r"bad\.yaml: not valid YAML"):
        load_signal_map(tmp_path / "bad.yaml")
    (tmp_path / "nodbc.yaml").write_text("\n".join(f"{k}: {v}" for k, v in MAP.items()))
    with pytest.raises(SignalMapError, match=r"nodbc\.yaml: key 'dbc': missing"):
        MappedInput(load_signal_map(tmp_path / "nodbc.yaml"))


def test_map_dbc_key_is_relative_to_the_map(dbc, tmp_path):
    (tmp_path / "m.yaml").write_text("dbc: pack.dbc\n" + "\n".join(
        f"{k}: {v}" for k, v in MAP.items()))
    assert MappedInput(load_signal_map(tmp_path / "m.yaml")).input_frame_id == 0x1A4


def node_config(signal_map: Path | None, period: float = 0.1) -> NodeConfig:
    return NodeConfig(cell=Path("config/cells/lfp-8ah.yaml").resolve(), estimator="ekf-dpr",
                      dbc=BmsCodec().path, signal_map=signal_map,
                      timing=TimingConfig(sample_period_s=period), initial_soc=0.5)


def test_daemon_node_on_a_signal_map_steps_as_on_pack_measurement(dbc, tmp_path):
    """The node fed the foreign pack's frames publishes what it publishes for the same
    cell samples on PACK_Measurement."""
    from bms_node.model import load_cell

    smap = tmp_path / "m.yaml"
    smap.write_text(f"dbc: {dbc}\n" + "\n".join(f"{k}: {v}" for k, v in MAP.items()))
    cell = load_cell(Path("config/cells/lfp-8ah.yaml"))
    outputs = []
    for mapped in (False, True):
        codec = BmsCodec()  # each run's output counters from 0
        cfg = node_config(smap if mapped else None)
        node = Node(kernel("ekf-dpr", cell, soc0=0.5, seed=0), codec, cfg, 0.0,
                    input_decoder(cfg, codec))
        published = []
        for k in range(40):
            i = -8.0 if k % 20 < 10 else 4.0
            v = 3.30 + 0.01 * i + 0.001 * (k % 7)  # 10 mΩ: a current step moves V
            frame = (pack_frame(dbc, k % 15, 3 * i, 2 * v) if mapped
                     else codec.encode_measurement(Measurement(k % 15, i, v)))
            decoded = (codec.decode(f) for f in node.on_frame(frame, 0.1 * k))
            published += [s for name, s in decoded if name in ("BMS_SOC", "BMS_Model")]
        outputs.append(published)  # (BMS_Diag has the step's wall time)
    assert len(outputs[0]) == 80
    assert outputs[0] == outputs[1]


def test_daemon_refuses_29_bit_ids_and_another_period(dbc, tmp_path):
    ext = tmp_path / "ext.yaml"
    ext.write_text(f"dbc: {dbc}\nmessage: Ext\ncurrent: I\ncurrent_sign: charge-positive\n"
                   "cell_voltage: U\n")
    with pytest.raises(SignalMapError, match=r"ext\.yaml: key 'message': Ext has the 29-bit "
                                             r"ID 0x431; the daemon reads 11-bit IDs only"):
        input_decoder(node_config(ext), BmsCodec())
    slow = tmp_path / "slow.yaml"
    slow.write_text(ext.read_text().replace("Ext", "Slow"))
    with pytest.raises(SignalMapError, match=r"slow\.yaml: key 'sample_period_s': Slow comes "
                                             r"every 1 s .* timing\.sample_period_s 0\.1 s"):
        input_decoder(node_config(slow), BmsCodec())
    assert input_decoder(node_config(slow, period=1.0), BmsCodec()).input_name == (
        "Slow")


def test_run_with_a_bad_signal_map_exits_78(tmp_path, capsys):
    bad = tmp_path / "map.yaml"
    bad.write_text("message: X\n")
    assert main(["run", "--signal-map", str(bad), "--interface", "virtual"]) == 78
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert f"{bad}: key 'current': missing" in err and "Traceback" not in err, err
