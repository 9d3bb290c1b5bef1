"""bms_node.can.secoc: truncated AES-CMAC and freshness, the receiver's window and replay
rejection, key rotation; the key and freshness files."""

import os

import pytest
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

from bms_node.can import secoc
from bms_node.can.secoc import AuthError, Signer, Verifier
from bms_node.can.secoc_files import (
    FreshnessFileError,
    KeyFileError,
    credential_path,
    load_keys,
    read_freshness,
    write_freshness,
)

KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")  # RFC 4493's example key
OTHER = bytes(range(16))
PDU = bytes.fromhex("a5013412000000f0")
DATA_ID = 289


def test_layout_pdu_truncated_freshness_then_truncated_cmac():
    signer = Signer(KEY, {DATA_ID: 0x1_2345_6789})
    out = signer.secure(DATA_ID, PDU)
    assert len(out) == secoc.SECURED_LENGTH == 20
    assert out[:8] == PDU
    assert int.from_bytes(out[8:12], "little") == 0x2345_6789  # the low 32 bits
    cmac = CMAC(algorithms.AES(KEY))
    cmac.update(DATA_ID.to_bytes(2, "big") + PDU + (0x1_2345_6789).to_bytes(8, "big"))
    assert out[12:] == cmac.finalize()[:8]
    assert signer.next_freshness(DATA_ID) == 0x1_2345_678A


def test_accepts_in_order_rejects_replay_and_tampering():
    signer, verifier = Signer(KEY), Verifier([KEY])
    frames = [signer.secure(DATA_ID, PDU) for _ in range(5)]
    for n, f in enumerate(frames, 1):
        v = verifier.verify(DATA_ID, f)
        assert (v.pdu, v.freshness, v.key_index) == (PDU, n, 0)
    for f in frames:  # a replay of any of them, the newest too
        with pytest.raises(AuthError) as exc:
            verifier.verify(DATA_ID, f)
        assert exc.value.reason == "stale"
    fresh = bytearray(signer.secure(DATA_ID, PDU))
    for i in (0, 7, 8, 19):  # PDU, freshness, MAC: every part is covered
        bad = bytearray(fresh)
        bad[i] ^= 0x01
        with pytest.raises(AuthError) as exc:
            verifier.verify(DATA_ID, bad)
        assert exc.value.reason in ("mac", "stale")
    assert verifier.verify(DATA_ID, fresh).freshness == 6  # failures moved nothing
    with pytest.raises(AuthError) as exc:  # the same frame under another data ID
        verifier.verify(305, Signer(KEY).secure(DATA_ID, PDU))
    assert exc.value.reason == "mac"


def test_wrong_key_and_key_rotation():
    old, new = Signer(KEY), Signer(OTHER, {DATA_ID: 100})
    with pytest.raises(AuthError) as exc:
        Verifier([OTHER]).verify(DATA_ID, old.secure(DATA_ID, PDU))
    assert exc.value.reason == "mac"
    rotating = Verifier([KEY, OTHER])
    assert rotating.verify(DATA_ID, old.secure(DATA_ID, PDU)).key_index == 0
    assert rotating.verify(DATA_ID, new.secure(DATA_ID, PDU)).key_index == 1
    with pytest.raises(ValueError, match=r"1\.\.2 keys"):
        Verifier([KEY, OTHER, KEY])


def test_gap_resynchronises_within_window_and_across_the_32_bit_wrap():
    start = (1 << 32) - 3
    verifier = Verifier([KEY], {DATA_ID: start - 1}, window=1_000_000)
    signer = Signer(KEY, {DATA_ID: start})
    assert verifier.verify(DATA_ID, signer.secure(DATA_ID, PDU)).freshness == start
    later = Signer(KEY, {DATA_ID: start + 999_999})  # 999 998 frames lost in between
    v = verifier.verify(DATA_ID, later.secure(DATA_ID, PDU))
    assert v.freshness == start + 999_999 and v.freshness > 1 << 32  # past the wrap
    beyond = Signer(KEY, {DATA_ID: v.freshness + 1_000_001})  # a jump beyond the window
    with pytest.raises(AuthError) as exc:
        verifier.verify(DATA_ID, beyond.secure(DATA_ID, PDU))
    assert exc.value.reason == "window"


def test_first_contact_trusts_the_first_valid_frame_then_rejects_older():
    signer = Signer(KEY, {DATA_ID: 5000})
    older = [signer.secure(DATA_ID, PDU) for _ in range(3)]
    newer = signer.secure(DATA_ID, PDU)
    verifier = Verifier([KEY])
    assert verifier.verify(DATA_ID, newer).freshness == 5003
    for f in older:
        with pytest.raises(AuthError) as exc:
            verifier.verify(DATA_ID, f)
        assert exc.value.reason == "stale"
    assert verifier.latest() == {DATA_ID: 5003}


def test_wrong_length_is_unauthenticated():
    with pytest.raises(AuthError) as exc:
        Verifier([KEY]).verify(DATA_ID, PDU)
    assert exc.value.reason == "unauthenticated"


def _key_file(tmp_path, text, mode=0o600):
    p = tmp_path / "pack.key"
    p.write_text(text)
    os.chmod(p, mode)
    return p


def test_key_file_one_or_two_keys_owner_only(tmp_path):
    p = _key_file(tmp_path, f"# pack node\n{KEY.hex()}  # current\n\n{OTHER.hex().upper()}\n")
    assert load_keys(p) == (KEY, OTHER)
    os.chmod(p, 0o644)
    with pytest.raises(KeyFileError, match=r"pack.key: .*group or others \(mode 0644\)"):
        load_keys(p)
    os.chmod(p, 0o640)
    with pytest.raises(KeyFileError, match="mode 0640"):
        load_keys(p)
    for text, match in ((KEY.hex()[:-2], "line 1: expected a 128-bit key"),
                        ("", "0 keys"), ((KEY.hex() + "\n") * 3, "3 keys")):
        with pytest.raises(KeyFileError, match=match):
            load_keys(_key_file(tmp_path, text))
    with pytest.raises(KeyFileError, match="no such key file"):
        load_keys(tmp_path / "missing.key")


def test_credential_path_needs_systemd(tmp_path):
    assert credential_path("pack.key", {"CREDENTIALS_DIRECTORY": str(tmp_path)}) == (
        tmp_path / "pack.key")
    with pytest.raises(KeyFileError, match=r"LoadCredential=pack\.key:PATH"):
        credential_path("pack.key", {})


def test_freshness_file_round_trip_and_refusals(tmp_path):
    p = tmp_path / "state.json.freshness"
    assert read_freshness(p) == {}
    write_freshness(p, {289: 12, 305: (1 << 40) + 7})
    assert read_freshness(p) == {289: 12, 305: (1 << 40) + 7}
    assert os.listdir(tmp_path) == [p.name]  # no temporary file left
    p.write_text('{"format": "bms-node secoc freshness", "version": 1, "freshness": '
                 '{"289": -1}}')
    with pytest.raises(FreshnessFileError, match="data ID 289: freshness -1 out of range"):
        read_freshness(p)
    p.write_text("{}")
    with pytest.raises(FreshnessFileError, match="not a freshness file"):
        read_freshness(p)
