"""The pack frames: the DBC section is the generator's, cell frames round-trip, the
outputs decode with cantools, a DBC too small for the pack is refused."""

from __future__ import annotations

import subprocess
from pathlib import Path

import cantools
import numpy as np
import pytest

from bms_node.can.codec import DbcError, DiagnosticsOut, FrameError, Status
from bms_node.can.pack_codec import PackCodec, PackOut

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "dbc" / "bms.dbc"


def test_dbc_holds_the_generated_pack_messages():
    section = subprocess.run([str(ROOT / "tools" / "pack-dbc")], capture_output=True,
                             text=True, check=True).stdout
    assert section in DBC.read_text()


def test_cell_voltages_round_trip_at_1_mv():
    codec = PackCodec(16)
    volts = 3.2 + 0.01 * np.arange(16) + 0.0004
    frames = codec.encode_cell_voltages(7, volts)
    assert len(frames) == 6  # 3 cells per frame
    got = np.full(16, np.nan)
    for f in frames:
        g = codec.decode_cell_voltages(f)
        assert g.counter == 7
        got[g.first:g.first + len(g.values)] = g.values
    np.testing.assert_allclose(got, volts, atol=0.0005 + 1e-9)
    bad = frames[2]
    bad.data[5] ^= 0x01
    with pytest.raises(FrameError, match="CRC"):
        codec.decode_cell_voltages(bad)


def test_pack_outputs_decode_with_cantools():
    codec = PackCodec(5)
    soc = np.array([0.50, 0.12, 0.55, 0.91, 0.48])
    out = PackOut(Status.TRACKING, 0.4, 0.02, 1, 3, soc, np.full(5, 0.015))
    frames = codec.encode_pack_outputs(out, DiagnosticsOut(10, 0.001, 0))
    db = cantools.database.load_file(str(DBC))
    names = [db.get_message_by_frame_id(f.arbitration_id).name for f in frames]
    assert names == ["BMS_PackSOC", "BMS_PackLimits", "BMS_CellSOC", "BMS_CellSOC",
                     "BMS_CellSOC", "BMS_Diag", "BMS_DiagRx"]
    decoded = [db.decode_message(f.arbitration_id, f.data) for f in frames]
    assert decoded[0]["PackSOC"] == pytest.approx(40.0) and decoded[0]["CellCount"] == 5
    assert (decoded[1]["MinCell"], decoded[1]["MaxCell"]) == (2, 4)
    assert decoded[1]["MinCellSOC"] == pytest.approx(12.0)
    cells = {k: v for d in decoded[2:5] for k, v in d.items() if k.startswith("Cell")}
    assert cells["Cell4_SOC"] == pytest.approx(91.0, abs=0.0125)
    assert cells["Cell5_SOC_Std"] == pytest.approx(1.5, abs=0.025)
    assert cells["Cell6_SOC"] == 0.0  # the last frame's slot past the pack


def test_a_dbc_without_the_cells_is_refused():
    with pytest.raises(DbcError, match="no signal Cell201_V"):
        PackCodec(201)
