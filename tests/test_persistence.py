"""StateStore: atomic save, every load failure named, crash leftovers harmless."""

from __future__ import annotations

import errno
import json
import os
import signal
import stat
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from bms_node import persistence
from bms_node.persistence import (
    BackgroundSaver,
    SavedState,
    StateFileCorrupt,
    StateFileError,
    StateFileIncompatible,
    StateFileMissing,
    StateFileTruncated,
    StateFileUnreadable,
    StatePayloadError,
    StateStore,
    StateWriteError,
)


def snapshot(seed: int = 0, n_particles: int = 200) -> dict:
    """An estimator-like snapshot: scalars, a 2x2 covariance, a particle cloud."""
    rng = np.random.default_rng(seed)
    return {
        "soc": 0.5 + 0.1 * rng.standard_normal(),
        "up_v": [float(x) for x in 0.01 * rng.standard_normal(2)],
        "wp": 0.3,
        "covariance": (1e-4 * np.eye(2)).tolist(),
        "particles": {
            "x": rng.standard_normal((n_particles, 2)).tolist(),
            "p": np.tile(1e-5 * np.eye(2), (n_particles, 1, 1)).tolist(),
            "weight": np.full(n_particles, 1.0 / n_particles).tolist(),
        },
        "step": 12345,
        "model": "dpr",
    }


@pytest.fixture
def store(tmp_path: Path) -> StateStore:
    return StateStore(tmp_path / "state.json")


def write_document(path: Path, **fields) -> None:
    """Write a state document with a correct checksum but arbitrary field values."""
    doc = {"format": persistence.FORMAT, "version": persistence.VERSION,
           "saved_at_unix_s": 1.0, "payload": {}}
    doc.update(fields)
    doc["sha256"] = persistence._checksum(
        persistence._dumps(doc["payload"]), persistence._dumps(doc["saved_at_unix_s"])
    )
    path.write_text(json.dumps(doc))


def test_round_trip_is_exact(store: StateStore) -> None:
    data = snapshot()
    data["tricky"] = [0.1, 1e-300, -0.0, 2.0**53 + 1, 5e-324, -1.7976931348623157e308]
    store.save(data, saved_at_unix_s=1765612800.25)
    loaded = store.read()
    assert loaded == SavedState(data, 1765612800.25)
    assert store.load() == data
    assert str(loaded.payload["tricky"][2]) == "-0.0"


def test_file_is_a_versioned_checksummed_document(store: StateStore) -> None:
    store.save({"soc": 0.5}, saved_at_unix_s=10.0)
    text = store.path.read_text()
    doc = json.loads(text)
    assert list(doc) == ["format", "version", "saved_at_unix_s", "sha256", "payload"]
    assert doc["format"] == "bms-node-state" and doc["version"] == 1
    assert len(doc["sha256"]) == 64 and int(doc["sha256"], 16) >= 0
    assert doc["payload"] == {"soc": 0.5}
    assert text.endswith("}\n")


def test_state_file_is_private(store: StateStore) -> None:
    store.save({"soc": 0.5})
    assert stat.S_IMODE(store.path.stat().st_mode) == 0o600


def test_numpy_values_are_saved_as_lists(store: StateStore) -> None:
    store.save({"cov": np.eye(2) * 1e-4, "soc": np.float32(0.5), "n": np.int64(3)})
    assert store.load() == {"cov": [[1e-4, 0.0], [0.0, 1e-4]], "soc": 0.5, "n": 3}


def test_missing_file(store: StateStore) -> None:
    with pytest.raises(StateFileMissing, match=r"state file .*state\.json: does not exist$"):
        store.load()


def test_missing_directory_on_load_and_save(tmp_path: Path) -> None:
    store = StateStore(tmp_path / "nope" / "state.json")
    with pytest.raises(StateFileMissing, match=r"directory .*nope does not exist"):
        store.load()
    with pytest.raises(StateWriteError, match=r"cannot be written: directory .*nope does not"):
        store.save({"soc": 0.5})
    assert not (tmp_path / "nope").exists()


def test_empty_file(store: StateStore) -> None:
    store.path.write_bytes(b"")
    with pytest.raises(StateFileTruncated, match=r"state\.json: is empty \(0 bytes\)"):
        store.load()


@pytest.mark.parametrize("fraction", [0.01, 0.3, 0.5, 0.9, 0.999])
def test_truncated_file(store: StateStore, fraction: float) -> None:
    store.save(snapshot())
    raw = store.path.read_bytes()
    store.path.write_bytes(raw[: int(len(raw) * fraction)])
    with pytest.raises(StateFileTruncated, match=r"state\.json: is truncated or not valid JSON"):
        store.load()


def test_not_utf8(store: StateStore) -> None:
    store.save(snapshot())
    raw = bytearray(store.path.read_bytes())
    raw[len(raw) // 2] = 0xFF
    store.path.write_bytes(bytes(raw))
    with pytest.raises(StateFileTruncated, match=r"not valid UTF-8 JSON"):
        store.load()


def flip_digit(raw: bytes, start: int) -> bytes:
    """Change the first digit at or after ``start`` to another digit (still valid JSON)."""
    out = bytearray(raw)
    i = next(j for j in range(start, len(out)) if chr(out[j]).isdigit())
    out[i] = ord("1") if out[i] != ord("1") else ord("2")
    return bytes(out)


def test_flipped_payload_byte_is_a_checksum_error(store: StateStore) -> None:
    store.save(snapshot())
    raw = store.path.read_bytes()
    store.path.write_bytes(flip_digit(raw, raw.index(b'"particles"')))
    with pytest.raises(StateFileCorrupt, match=r"state\.json: checksum mismatch .* is corrupt"):
        store.load()


def test_flipped_timestamp_byte_is_a_checksum_error(store: StateStore) -> None:
    store.save({"soc": 0.5}, saved_at_unix_s=1765612800.25)
    raw = store.path.read_bytes()
    store.path.write_bytes(flip_digit(raw, raw.index(b'"saved_at_unix_s"')))
    with pytest.raises(StateFileCorrupt, match="checksum mismatch"):
        store.load()


def test_wrong_version(store: StateStore) -> None:
    write_document(store.path, version=2)
    with pytest.raises(StateFileIncompatible, match=r"has format version 2; .* version 1 only"):
        store.load()


def test_version_true_is_not_version_1(store: StateStore) -> None:
    write_document(store.path, version=True)
    with pytest.raises(StateFileIncompatible, match="format version True"):
        store.load()


def test_wrong_format(store: StateStore) -> None:
    write_document(store.path, format="something-else")
    with pytest.raises(StateFileIncompatible, match=r"not a 'bms-node-state' document"):
        store.load()


def test_json_that_is_not_an_object(store: StateStore) -> None:
    store.path.write_text("[1, 2, 3]")
    with pytest.raises(StateFileIncompatible, match=r"not a 'bms-node-state' document"):
        store.load()


def test_missing_fields(store: StateStore) -> None:
    store.path.write_text('{"format": "bms-node-state", "version": 1}')
    with pytest.raises(StateFileIncompatible, match=r"lacks field.*saved_at_unix_s, sha256, pay"):
        store.load()


def test_wrong_payload_type(store: StateStore) -> None:
    write_document(store.path, payload=[0.5, 0.1])
    with pytest.raises(StatePayloadError, match="payload is a JSON list, expected an object"):
        store.load()


def test_non_finite_number_in_file(store: StateStore) -> None:
    # a value no timestamp or checksum contains (a plain "0.5" also matched the save time)
    store.save({"soc": 0.123456789})
    text = store.path.read_text()
    assert text.count("0.123456789") == 1
    store.path.write_text(text.replace("0.123456789", "NaN"))
    with pytest.raises(StateFileTruncated, match="non-finite number NaN"):
        store.load()


def test_directory_at_the_path(store: StateStore) -> None:
    store.path.mkdir()
    with pytest.raises(StateFileUnreadable, match="is a directory"):
        store.load()


def test_every_load_failure_is_a_state_file_error(store: StateStore) -> None:
    for content in (b"", b"{", b"null", b'{"format":"bms-node-state","version":1}'):
        store.path.write_bytes(content)
        with pytest.raises(StateFileError):
            store.load()


@pytest.mark.parametrize("bad", [{"soc": float("nan")}, {"soc": float("inf")}, {"f": object()}])
def test_unsavable_snapshot_leaves_old_file(store: StateStore, bad: dict) -> None:
    store.save({"soc": 0.5})
    with pytest.raises(StatePayloadError, match="cannot be saved as JSON"):
        store.save(bad)
    assert store.load() == {"soc": 0.5}
    assert sorted(p.name for p in store.path.parent.iterdir()) == ["state.json"]


def test_snapshot_must_be_a_mapping(store: StateStore) -> None:
    with pytest.raises(StatePayloadError, match="snapshot is a list, expected a mapping"):
        store.save([0.5])  # type: ignore[arg-type]


def test_failed_write_leaves_old_file_and_no_temp(
    store: StateStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    store.save({"soc": 0.5})

    def fail(*_args: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(persistence.os, "replace", fail)
    with pytest.raises(StateWriteError, match=r"state\.json: cannot be written: No space left"):
        store.save({"soc": 0.6})
    assert store.load() == {"soc": 0.5}
    assert sorted(p.name for p in store.path.parent.iterdir()) == ["state.json"]


@pytest.mark.parametrize(("code", "fails"), [(errno.EINVAL, False), (errno.EIO, True)])
def test_directory_fsync_errors(
    store: StateStore, monkeypatch: pytest.MonkeyPatch, code: int, fails: bool
) -> None:
    """A file system that cannot fsync directories (EINVAL) still saves; EIO is an error."""
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        if stat.S_ISDIR(os.fstat(fd).st_mode):
            raise OSError(code, os.strerror(code))
        real_fsync(fd)

    monkeypatch.setattr(persistence.os, "fsync", fsync)
    if fails:
        with pytest.raises(StateWriteError, match="cannot be written"):
            store.save({"soc": 0.5})
    else:
        store.save({"soc": 0.5})
        assert store.load() == {"soc": 0.5}


KILLER = textwrap.dedent(
    """
    import os, signal, sys
    from bms_node import persistence
    def die(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGKILL)
    setattr(persistence.os, sys.argv[2], die)
    persistence.StateStore(sys.argv[1]).save({"soc": 0.9, "pad": list(range(5000))})
    """
)


@pytest.mark.parametrize("killed_at", ["fsync", "replace"])
def test_kill_during_save_keeps_old_file(store: StateStore, killed_at: str) -> None:
    """A real SIGKILL inside save (before fsync / before rename): old state survives."""
    store.save({"soc": 0.5})
    proc = subprocess.run(
        [sys.executable, "-c", KILLER, str(store.path), killed_at], capture_output=True
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    leftovers = sorted(store.path.parent.glob(".state.json.*.tmp"))
    assert len(leftovers) == 1 and leftovers[0].stat().st_size > 0
    assert StateStore(store.path).load() == {"soc": 0.5}

    restarted = StateStore(store.path)
    restarted.save({"soc": 0.51})
    assert not leftovers[0].exists()
    assert restarted.load() == {"soc": 0.51}


def test_stale_temp_cleanup_touches_only_our_temp_files(store: StateStore) -> None:
    ours = store.path.parent / ".state.json.abc123.tmp"
    other = [store.path.parent / n for n in (".other.json.x.tmp", "state.json.bak", "notes.tmp")]
    for p in (ours, *other):
        p.write_text("x")
    assert store.remove_stale_temp_files() == [ours]
    assert all(p.exists() for p in other)


def test_readers_never_see_a_partial_file(store: StateStore) -> None:
    """A reader racing 50 saves always loads a complete old or new state."""
    store.save(snapshot(0))
    expected = {snapshot(i)["soc"] for i in range(50)}
    seen: set[float] = set()
    errors: list[Exception] = []
    done = threading.Event()

    def reader() -> None:
        while not done.is_set():
            try:
                seen.add(store.load()["soc"])
            except StateFileError as exc:
                errors.append(exc)

    thread = threading.Thread(target=reader)
    thread.start()
    try:
        for i in range(1, 50):
            store.save(snapshot(i))
    finally:
        done.set()
        thread.join()
    assert errors == []
    assert seen <= expected and seen
    assert store.load() == snapshot(49)


def test_take_due_throttles_on_passed_in_time(store: StateStore) -> None:
    assert store.take_due(100.0)
    assert not store.due(100.5) and not store.take_due(100.999)
    assert store.take_due(101.0)
    assert store.take_due(50.0)  # clock went backwards: due


def test_min_interval_must_be_non_negative(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="min_interval_s must be >= 0"):
        StateStore(tmp_path / "s.json", min_interval_s=-1.0)
    with pytest.raises(ValueError, match="min_interval_s must be >= 0"):
        StateStore(tmp_path / "s.json", min_interval_s=float("nan"))


def test_path_accepts_str(tmp_path: Path) -> None:
    store = StateStore(os.fspath(tmp_path / "s.json"))
    store.save({"soc": 0.5})
    assert store.load() == {"soc": 0.5}


class GatedStore(StateStore):
    """A StateStore whose saves wait for ``gate``; records what it saved."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.gate = threading.Event()
        self.started = threading.Event()
        self.saved: list[dict] = []

    def save(self, snapshot, saved_at_unix_s=None) -> None:
        self.started.set()
        assert self.gate.wait(10.0)
        super().save(snapshot, saved_at_unix_s)
        self.saved.append(dict(snapshot))


def test_background_saver_writes_on_close(store: StateStore) -> None:
    saver = BackgroundSaver(store, on_error=pytest.fail)
    saver.submit({"soc": 0.5}, saved_at_unix_s=7.0)
    assert saver.close()
    assert store.read() == SavedState({"soc": 0.5}, 7.0)
    with pytest.raises(RuntimeError, match="closed"):
        saver.submit({"soc": 0.6})


def test_background_saver_never_blocks_and_keeps_only_the_newest(tmp_path: Path) -> None:
    store = GatedStore(tmp_path / "state.json")
    saver = BackgroundSaver(store, on_error=pytest.fail)
    saver.submit({"soc": 0.1})
    assert store.started.wait(5.0)  # the worker is inside save(), held at the gate
    for soc in (0.2, 0.3, 0.4):
        saver.submit({"soc": soc})  # returns at once although the disk "hangs"
    assert store.saved == []
    store.gate.set()
    assert saver.close()
    assert store.saved == [{"soc": 0.1}, {"soc": 0.4}]
    assert store.load() == {"soc": 0.4}


def test_background_saver_reports_errors_and_carries_on(tmp_path: Path) -> None:
    store = StateStore(tmp_path / "later" / "state.json")
    errors: list[Exception] = []
    saver = BackgroundSaver(store, on_error=errors.append)
    saver.submit({"soc": float("nan")})
    saver.submit({"soc": 0.5})
    (tmp_path / "later").mkdir()
    saver.submit({"soc": 0.6})
    assert saver.close()
    assert all(isinstance(e, StatePayloadError | StateWriteError) for e in errors)
    assert store.load() == {"soc": 0.6}


# --- hostile paths (issue 11 item 6): never followed, never replaced, never blocking --------

def _symlink_to_target(tmp_path: Path) -> tuple[Path, Path, bytes]:
    target = tmp_path / "precious.txt"
    target.write_bytes(b"not a state file, and it must stay so\n")
    link = tmp_path / "state.json"
    link.symlink_to(target)
    return link, target, target.read_bytes()


def _special(tmp_path: Path, kind: str) -> Path:
    if kind == "fifo":
        os.mkfifo(tmp_path / "state.fifo")
        return tmp_path / "state.fifo"
    return Path(kind)


@pytest.mark.parametrize("kind", ["symlink", "/dev/null", "/dev/zero", "fifo"])
def test_hostile_state_paths_are_refused_and_left_untouched(tmp_path: Path, kind: str,
                                                           monkeypatch) -> None:
    real_replace = os.replace

    def guarded_replace(src, dst):  # a regression must fail the test, not clobber /dev/null
        if not Path(dst).parent.samefile(tmp_path) or Path(dst).is_symlink():
            raise AssertionError(f"save would have replaced {dst}")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", guarded_replace)
    if kind == "symlink":
        path, target, before = _symlink_to_target(tmp_path)
    else:
        path = target = _special(tmp_path, kind)
        before = None
    mode = os.lstat(path).st_mode
    assert persistence.check_path(path) is not None
    store = StateStore(path)
    # a FIFO without a writer would block a plain open() forever: run it with a deadline
    result: list[BaseException | None] = []
    worker = threading.Thread(target=lambda: result.append(_raises(store.load)), daemon=True)
    worker.start()
    worker.join(5.0)
    assert not worker.is_alive(), "load() blocked"
    assert isinstance(result[0], StateFileUnreadable)
    assert "not a regular file" in str(result[0]) or "symbolic link" in str(result[0])
    with pytest.raises(StateWriteError, match="not a regular file"):
        store.save(snapshot())
    assert os.lstat(path).st_mode == mode  # not replaced by a regular file
    if before is not None:
        assert target.read_bytes() == before and path.is_symlink()
    assert not list(path.parent.glob(f".{path.name}.*.tmp"))  # no temp file left behind


def _raises(fn) -> BaseException | None:
    try:
        fn()
    except BaseException as exc:
        return exc
    return None


def test_a_symlinked_directory_is_fine_only_the_file_itself_must_not_be_a_link(
        tmp_path: Path) -> None:
    """systemd's DynamicUser makes /var/lib/NAME a symlink to private/NAME: that works."""
    (tmp_path / "private").mkdir()
    (tmp_path / "state").symlink_to(tmp_path / "private")
    store = StateStore(tmp_path / "state" / "state.json")
    store.save({"soc": 0.25})
    assert store.load() == {"soc": 0.25}
    assert (tmp_path / "private" / "state.json").is_file()


def test_read_is_bounded_even_if_the_size_lies(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "state.json"
    path.write_bytes(b"x" * 4096)
    monkeypatch.setattr(persistence, "MAX_FILE_BYTES", 1000)
    with pytest.raises(StateFileUnreadable, match="larger than the 1000 allowed"):
        StateStore(path).load()


def test_save_errors_are_rate_limited_with_exact_totals_at_close(tmp_path: Path, caplog) -> None:
    """An unwritable location: every save fails; the first is reported at once, then one
    per interval saying how many more failed; close() logs the exact count."""
    store = StateStore(tmp_path / "gone" / "state.json")
    now = [0.0]
    reported: list[Exception] = []
    saver = BackgroundSaver(store, on_error=reported.append, error_interval_s=30.0,
                            clock=lambda: now[0])
    for k in range(120):  # 60 s of saves every 0.5 s, each waited for
        now[0] = 0.5 * k
        saver.submit({"soc": 0.5})
        deadline = time.monotonic() + 5.0
        while saver.saves <= k and time.monotonic() < deadline:
            time.sleep(0.0005)
    assert saver.failures == 120 and saver.saves == 120
    assert len(reported) == 2
    assert "does not exist" in str(reported[0])
    assert "(59 more failed saves in the last 30 s)" in str(reported[1])
    with caplog.at_level("ERROR", logger="bms_node.persistence"):
        assert saver.close()
    assert "120 of 120 saves failed" in caplog.text


# -- one file, one process; never a foreign file (issue 23) --------------------------------

FOREIGN = b"cell: lfp-8ah\nestimator: ekpf-dpr\ndbc: bms\n"


def _untouched(path: Path, content: bytes, mtime_ns: int) -> bool:
    return path.read_bytes() == content and path.stat().st_mtime_ns == mtime_ns


def test_a_foreign_file_is_never_claimed_nor_overwritten(tmp_path: Path) -> None:
    path = tmp_path / "node.yaml"
    path.write_bytes(FOREIGN)
    mtime = path.stat().st_mtime_ns
    store = StateStore(path)
    with pytest.raises(persistence.StateFileForeign,
                       match=r"node\.yaml: holds something else \(starting 'cell: lfp-8ah\\n"
                             r"estimator: ekpf-dpr\\ndbc: b'\), not a bms-node-state file: "
                             r"refused, it is never overwritten"):
        store.claim()
    with pytest.raises(StateWriteError, match="not written: holds something else"):
        store.save({"soc": 0.5})
    assert _untouched(path, FOREIGN, mtime)
    assert not list(tmp_path.glob(".node.yaml.*.tmp"))


@pytest.mark.parametrize("content", [
    b"",  # empty: nothing to lose
    b'{"format":"bms-node-state","version":1,"saved_at_unix_s":1.0,"sha',  # ours, cut short
    b'{\n  "version": 2,\n  "format": "bms-node-state",\n  "payload": {}\n}\n',  # ours, edited
])
def test_empty_or_own_files_are_claimed_and_replaced(tmp_path: Path, content: bytes) -> None:
    store = StateStore(tmp_path / "state.json")
    store.path.write_bytes(content)
    assert store.claim() is None
    store.save({"soc": 0.5})
    assert store.load() == {"soc": 0.5}
    store.release()


@pytest.mark.parametrize("content", [
    b"not json at all", b"[1, 2, 3]", b'{"format": "something-else"}', b"\xff\xfe\x00",
    b'{"payload": {}, "x": "' + b"y" * 5000 + b'", "format": "bms-node-state"}',  # too late
])
def test_what_does_not_look_like_a_state_file_is_foreign(tmp_path: Path,
                                                         content: bytes) -> None:
    store = StateStore(tmp_path / "state.json")
    store.path.write_bytes(content)
    with pytest.raises(persistence.StateFileForeign):
        store.claim()
    assert store.path.read_bytes() == content


def test_a_second_claim_is_refused_naming_the_holder(tmp_path: Path) -> None:
    first, second = StateStore(tmp_path / "state.json"), StateStore(tmp_path / "state.json")
    assert first.claim() is None
    assert first.lock_path == tmp_path / ".state.json.lock"
    assert first.lock_path.read_text() == f"{os.getpid()}\n"
    with pytest.raises(persistence.StateFileLocked,
                       match=rf"state\.json: is in use by another process \(pid {os.getpid()}; "
                             r"lock .*\.state\.json\.lock\): refused"):
        second.claim()
    first.release()
    assert second.claim() is None  # released: free again
    second.release()


_HOLD = """
import sys, time
from bms_node.persistence import StateStore
store = StateStore(sys.argv[1])
assert store.claim() is None
print("held", flush=True)
time.sleep(30)
"""


def test_the_lock_holds_across_processes_and_dies_with_its_holder(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(path)], stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "held\n"
        with pytest.raises(persistence.StateFileLocked, match=rf"\(pid {holder.pid}; lock"):
            StateStore(path).claim()
    finally:
        holder.kill()
        holder.wait()
    store = StateStore(path)
    assert store.claim() is None  # the kernel dropped the dead holder's lock
    store.release()


def test_claim_without_a_directory_reports_instead_of_raising(tmp_path: Path) -> None:
    store = StateStore(tmp_path / "later" / "state.json")
    problem = store.claim()
    assert problem is not None and "cannot be opened" in problem
    assert not (tmp_path / "later").exists()
