"""bms_node.service.auth: the gate in front of the node (frames in, authentic frames or a
counted rejection out), its alarm, its freshness file, BMS_DiagAuth, and the security
section of node.yaml."""

import os

import can
import pytest
import yaml

from bms_node.can.codec import BmsCodec, Measurement, Status, default_dbc_path
from bms_node.can.secoc import Signer
from bms_node.can.secoc_files import KeyFileError, read_freshness
from bms_node.service import config as node_config
from bms_node.service.auth import ALARM_HOLD_S, input_pdus, load_gate
from bms_node.service.config import ConfigError, SecurityConfig
from bms_node.service.status import StatusLogic

KEY = bytes(range(16))


@pytest.fixture
def codec():
    return BmsCodec()


def _gate(tmp_path, latest=None, key=KEY):
    key_file = tmp_path / "pack.key"
    key_file.write_text(key.hex() + "\n")
    key_file.chmod(0o600)
    if latest is not None:
        from bms_node.can.secoc_files import write_freshness
        write_freshness(tmp_path / "daemon.freshness", latest)
    sec = SecurityConfig(True, key_file, None, tmp_path / "daemon.freshness")
    return load_gate(default_dbc_path(), sec, None,
                     input_pdus(default_dbc_path(), {"PACK_Measurement": 288}, None))


def _secured(signer, frame):
    return can.Message(arbitration_id=289, is_extended_id=False, is_fd=True,
                       data=signer.secure(289, frame.data), timestamp=12.5)


def test_verified_frame_comes_out_as_the_authentic_frame(tmp_path, codec):
    gate, signer = _gate(tmp_path), Signer(KEY)
    plain = codec.encode_measurement(Measurement(3, -12.5, 3.3))
    out = gate.admit(_secured(signer, plain), 1.0)
    assert out is not None
    assert (out.arbitration_id, bytes(out.data), out.is_fd, out.timestamp) == (
        288, bytes(plain.data), False, 12.5)
    assert codec.decode_measurement(out) == codec.decode_measurement(plain)
    assert gate.receive_ids == [288, 289]
    error = can.Message(is_error_frame=True, arbitration_id=0x40)
    assert gate.admit(error, 1.0) is error  # bus errors are the node's business


def test_plain_forged_and_replayed_frames_are_counted_and_raise_the_alarm(tmp_path, codec):
    gate, signer = _gate(tmp_path), Signer(KEY)
    status = StatusLogic(0.02)
    gate.bind(status)
    plain = codec.encode_measurement(Measurement(0, -100.0, 3.3))
    good = _secured(signer, plain)
    assert gate.admit(good, 0.0) is not None
    assert gate.admit(plain, 0.1) is None  # the plain frame: unauthenticated
    forged = _secured(Signer(os.urandom(16), {289: 2}), plain)
    assert gate.admit(forged, 0.2) is None
    assert not status.auth_failure  # two rejections: not yet a burst
    assert gate.admit(good, 0.3) is None  # a replay
    assert status.auth_failure and gate.alarmed(0.3)
    assert dict(gate.rejected) == {"unauthenticated": 1, "mac": 1, "stale": 1}
    gate.on_tick(0.3 + ALARM_HOLD_S + 0.01)
    assert not status.auth_failure
    assert status.update(fault=False, stale=True, rejected_while_stale=False,
                         initialized=True, soc_std=0.1) == Status.INPUT_STALE
    (diag,) = gate.on_tick(5.0)
    name, values = BmsCodec(messages=("BMS_DiagAuth",)).decode(diag)
    assert name == "BMS_DiagAuth"
    assert (values["RejUnauth"], values["RejMac"], values["RejStale"], values["RejWindow"],
            values["AuthKey"]) == (1, 1, 1, 0, 1)


def test_freshness_survives_a_restart_of_the_gate(tmp_path, codec):
    signer = Signer(KEY)
    frames = [_secured(signer, codec.encode_measurement(Measurement(k, 1.0, 3.3)))
              for k in range(4)]
    gate = _gate(tmp_path)
    for f in frames[:3]:
        assert gate.admit(f, 0.0) is not None
    gate.close()
    assert read_freshness(tmp_path / "daemon.freshness") == {289: 3}
    again = _gate(tmp_path)
    assert [again.admit(f, 1.0) is not None for f in frames] == [False, False, False, True]
    assert again.rejected["stale"] == 3


def test_key_file_readable_by_others_is_refused(tmp_path):
    key_file = tmp_path / "pack.key"
    key_file.write_text(KEY.hex() + "\n")
    key_file.chmod(0o644)
    sec = SecurityConfig(True, key_file, None, tmp_path / "f")
    with pytest.raises(KeyFileError, match="mode 0644"):
        load_gate(default_dbc_path(), sec, None, [])


def _cfg(text, tmp_path):
    base = "{cell: lfp-8ah, estimator: ekpf-dpr, dbc: bms, "
    return node_config.from_dict(yaml.safe_load(base + text + "}"), "node.yaml", tmp_path)


def test_security_section(tmp_path):
    assert _cfg("security: off", tmp_path).security == SecurityConfig()
    cfg = _cfg("state_file: s.json, security: {mode: on, key_file: k}", tmp_path)
    assert (cfg.security.enabled, cfg.security.key_file) == (True, tmp_path / "k")
    for text, match in (
            ("security: on", "security.key_file': missing"),
            ("security: {mode: on, key_file: k}", "security.freshness_file': missing"),
            ("security: {mode: yes please}", "security.mode': expected on or off"),
            ("security: {mode: on, key_credential: a/b, state_file: s}", "unknown key"),
            ("state_file: s, security: {mode: on, key_credential: ../k}", "not a path"),
            ("security: {freshness_window: 0}", "freshness_window': must be in")):
        with pytest.raises(ConfigError, match=match):
            _cfg(text, tmp_path)


FD_ENUM = ",".join(['"StandardCAN"', '"ExtendedCAN"', '"reserved"', '"J1939PG"',
                    *['"reserved"'] * 10, '"StandardCAN_FD"', '"ExtendedCAN_FD"'])
VEHICLE_DBC = f'''VERSION ""
NS_ :
BS_:
BU_: PACK BMS
BO_ 420 PackStatus: 8 PACK
 SG_ PackCurrent : 0|16@1- (0.1,0) [-3276.8|3276.7] "A" BMS
 SG_ PackVoltage : 16|16@1+ (0.01,0) [0|655.35] "V" BMS
BO_ 421 PackStatusSec: 20 PACK
 SG_ Sec_PDU : 0|64@1+ (1,0) [0|18446744073709551615] "" BMS
 SG_ Sec_Freshness : 64|32@1+ (1,0) [0|4294967295] "" BMS
 SG_ Sec_MAC : 96|64@1+ (1,0) [0|18446744073709551615] "" BMS
BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_DEF_ BO_ "SecOCDataID" INT 0 65535;
BA_DEF_ BO_ "VFrameFormat" ENUM {FD_ENUM};
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_DEF_DEF_ "SecOCDataID" 0;
BA_DEF_DEF_ "VFrameFormat" "StandardCAN";
BA_ "GenMsgCycleTime" BO_ 420 100;
BA_ "SecOCDataID" BO_ 421 4200;
BA_ "VFrameFormat" BO_ 421 14;
'''


def test_a_vehicles_own_secured_frame_through_the_signal_map(tmp_path):
    from bms_node.can.signal_map import SignalMapError, from_dict

    (tmp_path / "vehicle.dbc").write_text(VEHICLE_DBC)
    base = {"dbc": "vehicle.dbc", "message": "PackStatus", "current": "PackCurrent",
            "current_sign": "charge-positive", "cell_voltage": "PackVoltage"}
    smap = from_dict({**base, "secured_message": "PackStatusSec"}, "map.yaml", tmp_path)
    (pdu,) = input_pdus(default_dbc_path(), {"PackStatus": 420}, smap)
    assert (pdu.frame_id, pdu.data_id, pdu.authentic_id) == (421, 4200, 420)
    with pytest.raises(SignalMapError, match=r"map\.yaml: key 'secured_message': missing"):
        input_pdus(default_dbc_path(), {"PackStatus": 420}, from_dict(base, "map.yaml",
                                                                        tmp_path))
    wrong = from_dict({**base, "secured_message": "PackStatus"}, "map.yaml", tmp_path)
    with pytest.raises(SignalMapError, match="expected a CAN FD frame of 20 bytes"):
        input_pdus(default_dbc_path(), {"PackStatus": 420}, wrong)


@pytest.mark.parametrize("case", ["mode 0644", "missing file", "no key configured"])
def test_bms_node_run_refuses_a_bad_key_with_one_line_and_exit_78(tmp_path, case):
    import subprocess
    import sys
    from pathlib import Path

    key = tmp_path / "pack.key"
    if case != "missing file":
        key.write_text(KEY.hex() + "\n")
        key.chmod(0o644 if case == "mode 0644" else 0o600)
    security = ("security: on\n" if case == "no key configured" else
                f"security:\n  mode: on\n  key_file: {key}\n  freshness_file: {tmp_path / 'f'}\n")
    shipped = (Path(node_config.__file__).parents[2] / "config" / "node.yaml").read_text()
    config = tmp_path / "node.yaml"
    config.write_text(shipped.split("\nsecurity:")[0] + "\n" + security)
    done = subprocess.run([str(Path(sys.executable).with_name("bms-node")), "run", "--config",
                           str(config), "--interface", "virtual", "--channel", "secoc-test"],
                          capture_output=True, text=True, timeout=120)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 78 and len(lines) == 1, done.stderr
    expected = {"mode 0644": f"{key}: key file is accessible by group or others (mode 0644)",
                "missing file": f"{key}: no such key file",
                "no key configured": "key 'security.key_file': missing"}[case]
    assert expected in lines[0]


def test_key_rotation_two_keys_valid_during_the_switch(tmp_path, codec, caplog):
    new_key = os.urandom(16)
    key_file = tmp_path / "pack.key"
    key_file.write_text(f"{KEY.hex()}\n{new_key.hex()}  # the next key\n")
    key_file.chmod(0o600)
    sec = SecurityConfig(True, key_file, None, tmp_path / "daemon.freshness")
    gate = load_gate(default_dbc_path(), sec, None,
                     input_pdus(default_dbc_path(), {"PACK_Measurement": 288}, None))
    plain = codec.encode_measurement(Measurement(1, 0.0, 3.3))
    old, new = Signer(KEY), Signer(new_key, {289: 10})
    with caplog.at_level("INFO", logger="bms_node.service.auth"):
        assert gate.admit(_secured(old, plain), 0.0) is not None
        assert gate.key_used == 1
        assert gate.admit(_secured(new, plain), 0.1) is not None
        assert gate.key_used == 2
        assert gate.admit(_secured(old, plain), 0.2) is None  # the old sender's counter is behind
    assert "verified under key 2 of 2" in caplog.text
    assert gate.rejected["stale"] == 1
