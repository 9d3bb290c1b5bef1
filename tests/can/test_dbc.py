"""dbc/bms.dbc: loads cleanly in two independent parsers and agrees with the code."""

import logging
import re
import subprocess
import sys
import warnings
from pathlib import Path

import canmatrix.formats
import cantools
import pytest

from bms_node.can import codec, power
from bms_node.can.codec import Status, default_dbc_path
from bms_node.can.pack_codec import PackCodec
from bms_node.can.temperature import TemperatureCodec

TEMPERATURE_MESSAGES = ("PACK_Temperature", "PACK_CellTemperature", "BMS_Temperature",
                        "SIM_ThermalTruth")

EXPECTED_SIGNALS = {
    codec.MEASUREMENT: {"Meas_CRC", "Meas_Counter", "Current", "Voltage"},
    codec.TRUTH: {"Truth_CRC", "Truth_Counter", "SOC_True", "Up_True"},
    codec.SOC: {"SOC_CRC", "SOC_Counter", "Status", "SOC", "SOC_Std", "Wp"},
    codec.MODEL: {"Model_CRC", "Model_Counter", "Up", "Rp", "Innovation"},
    codec.DIAG: {"Diag_CRC", "Diag_Counter", "RxAccepted", "StepTime", "MissedCycles"},
    codec.DIAG_RX: {"DiagRx_CRC", "DiagRx_Counter", "RejDlc", "RejCrc", "RejCounter",
                    "RejRange"},
    # the pack's frames, every cell's signals named (tools/pack-dbc): 200 cells
    "PACK_CellVoltage": {"CellV_CRC", "CellV_Counter", "CellV_Group",
                         *(f"Cell{n}_V" for n in range(1, 201))},
    "SIM_CellTruth": {"CellTruth_CRC", "CellTruth_Counter", "CellTruth_Group",
                      *(f"Cell{n}_SOC_True" for n in range(1, 201))},
    "BMS_PackSOC": {"PackSOC_CRC", "PackSOC_Counter", "PackStatus", "PackSOC", "PackSOC_Std",
                    "CellCount"},
    "BMS_PackLimits": {"PackLim_CRC", "PackLim_Counter", "MinCellSOC", "MaxCellSOC", "MinCell",
                       "MaxCell"},
    "BMS_CellSOC": {"CellSOC_CRC", "CellSOC_Counter", "CellSOC_Group",
                    *(f"Cell{n}_SOC{s}" for n in range(1, 201) for s in ("", "_Std"))},
    # state of power (bms_node.can.power)
    "BMS_PowerLimits": {"PowLim_CRC", "PowLim_Counter", "PowLim_Horizon", "ChargeCurrentLimit",
                        "DischargeCurrentLimit", "ChargeLimitCell", "DischargeLimitCell"},
    "BMS_PowerLimitsW": {"PowLimW_CRC", "PowLimW_Counter", "PowLimW_Horizon",
                         "ChargePowerLimit", "DischargePowerLimit"},
    # temperature frames (tools/pack-dbc, bms_node.can.temperature)
    "PACK_Temperature": {"PackT_CRC", "PackT_Counter", "PackT_Min", "PackT_Max",
                         "PackT_Ambient", "PackT_Sensors"},
    "PACK_CellTemperature": {"CellT_CRC", "CellT_Counter", "CellT_Group",
                             *(f"Cell{n}_T" for n in range(1, 201))},
    "BMS_Temperature": {"BmsT_CRC", "BmsT_Counter", "BmsT_UsedMin", "BmsT_UsedMax",
                        "BmsT_Status", "BmsT_Substituted"},
    "SIM_ThermalTruth": {"ThermTruth_CRC", "ThermTruth_Counter", "ThermTruth_Group",
                         *(f"Cell{n}_T_True" for n in range(1, 201))},
    # input authentication (bms_node.can.secoc, bms_node.service.auth)
    "PACK_MeasurementSec": {"SecMeas_PDU", "SecMeas_Freshness", "SecMeas_MAC"},
    "PACK_CellVoltageSec": {"SecCellV_PDU", "SecCellV_Freshness", "SecCellV_MAC"},
    "BMS_DiagAuth": {"DiagAuth_CRC", "DiagAuth_Counter", "AuthKey", "RejUnauth", "RejMac",
                     "RejStale", "RejWindow"},
}
#: secured CAN FD frames: the classic PDU inside carries the E2E header
SECURED = {"PACK_MeasurementSec": "PACK_Measurement", "PACK_CellVoltageSec": "PACK_CellVoltage"}
CELL_SIGNAL = re.compile(r"Cell\d+_")  # one per cell: the multiplexer's comment covers them


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(default_dbc_path()), strict=True)


def test_cantools_strict_loads_without_warnings(caplog):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with caplog.at_level(logging.WARNING):
            cantools.database.load_file(str(default_dbc_path()), strict=True)
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_canmatrix_loads_without_warnings(caplog):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with caplog.at_level(logging.WARNING):
            matrix = canmatrix.formats.loadp_flat(str(default_dbc_path()))
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING], caplog.text
    assert {f.name for f in matrix.frames} == set(EXPECTED_SIGNALS)
    assert {f.name: f.cycle_time for f in matrix.frames} == dict.fromkeys(EXPECTED_SIGNALS, 100)
    assert {ecu.name for ecu in matrix.ecus} == {"PACK", "BMS"}


def test_messages_and_signals_match_code(db):
    assert {m.name: {s.name for s in m.signals} for m in db.messages} == EXPECTED_SIGNALS
    ids = {m.name: m.frame_id for m in db.messages}
    c, sop, t = PackCodec(200), codec.BmsCodec(messages=power.MESSAGES), TemperatureCodec(200)
    names = set(EXPECTED_SIGNALS) - set(SECURED) - {"BMS_DiagAuth"}
    assert {name: (sop if name in power.MESSAGES else t if name in TEMPERATURE_MESSAGES
                   else c).frame_id(name) for name in names} == {
        k: v for k, v in ids.items() if k in names}
    assert len(set(ids.values())) == len(ids)


def test_secured_frames_are_can_fd_with_pdu_freshness_mac(db):
    for name, authentic in SECURED.items():
        m = db.get_message_by_name(name)
        assert (m.is_fd, m.length, m.cycle_time, m.senders) == (True, 20, 100, ["PACK"])
        assert int(m.dbc.attributes["SecOCDataID"].value) == m.frame_id
        assert m.frame_id == db.get_message_by_name(authentic).frame_id + 1
        assert sorted((s.start, s.length) for s in m.signals) == [(0, 64), (64, 32), (96, 64)]
        assert m.comment and all(s.comment for s in m.signals)


def test_every_message_is_cyclic_100ms_with_e2e_header(db):
    for m in db.messages:
        if m.name in SECURED:
            continue
        assert m.cycle_time == 100, m.name
        assert m.length == 8, m.name
        assert m.comment, m.name
        assert int(m.dbc.attributes["E2EDataID"].value) == m.frame_id, m.name
        crc_name, counter_name = codec.E2E_SIGNALS[m.name]
        crc, counter = m.get_signal_by_name(crc_name), m.get_signal_by_name(counter_name)
        assert (crc.start, crc.length, counter.start, counter.length) == (0, 8, 8, 4), m.name
        assert (counter.minimum, counter.maximum) == (0, 14), m.name
        for s in m.signals:
            assert s.comment or CELL_SIGNAL.match(s.name), f"{m.name}.{s.name}"
            assert s.minimum is not None and s.maximum is not None, f"{m.name}.{s.name}"


def test_senders_and_receivers(db):
    senders = {m.name: m.senders for m in db.messages}
    assert senders[codec.MEASUREMENT] == ["PACK"] and senders[codec.TRUTH] == ["PACK"]
    assert all(senders[name] == ["BMS"] for name in codec.OUTPUTS)
    meas = db.get_message_by_name(codec.MEASUREMENT)
    assert all(s.receivers == ["BMS"] for s in meas.signals)


def test_measurement_resolution_and_range(db):
    meas = db.get_message_by_name(codec.MEASUREMENT)
    current, voltage = meas.get_signal_by_name("Current"), meas.get_signal_by_name("Voltage")
    assert current.is_signed and current.scale <= 0.001 and current.unit == "A"
    assert current.minimum <= -500 and current.maximum >= 500
    assert voltage.scale <= 0.001 and voltage.unit == "V"


def test_output_units_and_resolution(db):
    soc = db.get_message_by_name(codec.SOC)
    assert soc.get_signal_by_name("SOC").scale == 0.01
    assert soc.get_signal_by_name("SOC").unit == "%"
    assert soc.get_signal_by_name("Wp").scale == 0.001
    model = db.get_message_by_name(codec.MODEL)
    assert model.get_signal_by_name("Up").unit == "mV"
    assert model.get_signal_by_name("Rp").unit == "mOhm"


def test_status_value_table_is_the_status_enum(db):
    choices = db.get_message_by_name(codec.SOC).get_signal_by_name("Status").choices
    assert {int(k): str(v) for k, v in choices.items()} == {s.value: s.name for s in Status}


def _layout(db: cantools.database.can.Database) -> dict:
    """Per frame ID: length, senders and each signal's name and bit layout."""
    return {m.frame_id: (m.length, m.senders,
                         {s.name: (s.start, s.length, s.byte_order) for s in m.signals})
            for m in db.messages}


def test_arxml_export_loads_back_into_cantools(db, tmp_path):
    # unique signal names: before, 'CRC'/'Counter' in all 6 messages gave "multiple elements
    # with path '/Cluster/CAN/CAN/CRC'". AUTOSAR 3.2.3: canmatrix's 4.1.0 export lacks the
    # BASE-TYPE-ENCODING cantools requires. Scaling, ranges and cycle times do not survive
    # either version (docs/guide/can-contract.md, E2E parameters).
    # AUTOSAR 3.2.3 has no CAN FD: canmatrix writes the secured FD frames with two RX
    # behaviours, which cantools refuses; they are left out of this export
    matrix = canmatrix.formats.loadp_flat(str(default_dbc_path()))
    for name in SECURED:
        matrix.del_frame(matrix.frame_by_name(name))
    api_out = tmp_path / "api.arxml"
    canmatrix.formats.dumpp({"": matrix}, str(api_out), arVersion="3.2.3")
    cli_out = tmp_path / "cli.arxml"
    canconvert = Path(sys.executable).with_name("canconvert")  # installed with canmatrix
    subprocess.run([str(canconvert), "--arxmlExportVersion", "3.2.3",
                    f"--deleteFrame={','.join(SECURED)}", str(default_dbc_path()),
                    str(cli_out)], check=True, capture_output=True, timeout=120)
    db = cantools.database.Database([m for m in db.messages if m.name not in SECURED])
    # canmatrix's export drops multiplexing: the pack frames' cell signals then overlap,
    # which strict loading refuses; every layout survives (docs/guide/can-contract.md, which
    # formats keep what)
    multiplexed = {m.frame_id for m in db.messages if m.is_multiplexed()}
    for out in (api_out, cli_out):
        back = cantools.database.load_file(str(out), strict=False)
        assert not any(m.is_multiplexed() for m in back.messages)
        assert _layout(back) == _layout(db)
        with pytest.raises(cantools.database.UnsupportedDatabaseFormatError, match="overlapping"):
            cantools.database.load_file(str(out))
        assert len(multiplexed) == 5
        assert {m.frame_id: m.name for m in back.messages} == {
            m.frame_id: f"FRAME_{m.name}" for m in db.messages}
