"""tools/vcan_setup.py without root: the module load order from modules.dep, which system call
inserts which file, the rtnetlink messages it sends and the acknowledgements it reads. (That
the kernel takes them is shown by every vcan test: the sandbox's VM sets vcan0 up with it.)"""

from __future__ import annotations

import errno
import importlib.util
import lzma
import socket
import struct
import subprocess
import sys
from types import ModuleType

import pytest

from bms_node import resources

SETUP_PATH = resources.sandbox_path().with_name("vcan_setup.py")

# the CAN part of the UML kernel's modules.dep (Debian user-mode-linux 7.2um1)
MODULES_DEP = """\
kernel/drivers/net/can/dev/can-dev.ko:
kernel/drivers/net/can/vcan.ko: kernel/drivers/net/can/dev/can-dev.ko
kernel/net/can/can.ko:
kernel/net/can/can-raw.ko: kernel/net/can/can.ko
kernel/net/can/can-bcm.ko: kernel/net/can/can.ko
kernel/net/can/j1939/can-j1939.ko: kernel/net/can/can.ko
kernel/a.ko.xz: kernel/b.ko.xz kernel/c.ko.xz
kernel/b.ko.xz: kernel/c.ko.xz
kernel/c.ko.xz:
"""


def load_setup() -> ModuleType:
    spec = importlib.util.spec_from_file_location("vcan_setup", SETUP_PATH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


vs = load_setup()


def test_it_ships_beside_the_sandbox():
    assert SETUP_PATH.is_file()
    assert "vcan_setup.py" in resources.sandbox_path().read_text()


def test_module_names_are_the_kernels():
    assert vs.module_name("kernel/net/can/can-raw.ko") == "can_raw"
    assert vs.module_name("kernel/net/can/j1939/can-j1939.ko.xz") == "can_j1939"
    assert vs.module_name("can-bcm") == "can_bcm"


def test_the_sandbox_modules_load_after_what_they_need_once_each():
    deps = vs.read_modules_dep(MODULES_DEP)
    order = vs.load_order(deps, set(), set(), ["can", "can-raw", "can-bcm", "can-dev", "vcan"])
    assert order == ["kernel/net/can/can.ko", "kernel/net/can/can-raw.ko",
                     "kernel/net/can/can-bcm.ko", "kernel/drivers/net/can/dev/can-dev.ko",
                     "kernel/drivers/net/can/vcan.ko"]
    # vcan alone brings can-dev first; a chain comes deepest first
    assert vs.load_order(deps, set(), set(), ["vcan"]) == [
        "kernel/drivers/net/can/dev/can-dev.ko", "kernel/drivers/net/can/vcan.ko"]
    assert vs.load_order(deps, set(), set(), ["a"]) == [
        "kernel/c.ko.xz", "kernel/b.ko.xz", "kernel/a.ko.xz"]


def test_built_in_and_loaded_modules_are_left_out():
    deps = vs.read_modules_dep(MODULES_DEP)
    builtin = vs.read_builtin("kernel/net/can/can.ko\nkernel/drivers/net/can/dev/can-dev.ko\n")
    assert builtin == {"can", "can_dev"}
    assert vs.load_order(deps, builtin, {"can_raw"}, ["can-raw", "can-bcm", "vcan"]) == [
        "kernel/net/can/can-bcm.ko", "kernel/drivers/net/can/vcan.ko"]
    assert vs.load_order(deps, set(), {"a"}, ["a", "can"]) == ["kernel/net/can/can.ko"]


def test_an_unknown_module_is_one_clear_error():
    deps = vs.read_modules_dep(MODULES_DEP)
    with pytest.raises(vs.SetupError, match=r"'slcan' is neither built in nor in modules\.dep"):
        vs.load_order(deps, set(), set(), ["vcan", "slcan"])


def test_loaded_modules_read_from_proc_modules(tmp_path):
    proc = tmp_path / "modules"
    proc.write_text("vcan 12288 0 - Live 0x0\ncan_dev 45056 1 vcan, Live 0x0\n")
    assert vs.loaded_modules(str(proc)) == {"vcan", "can_dev"}
    assert vs.loaded_modules(str(tmp_path / "none")) == set()  # a kernel without modules


@pytest.fixture
def syscalls(monkeypatch):
    """The system calls insert_module makes, recorded instead of made (on x86_64)."""
    calls: list[tuple] = []
    monkeypatch.setattr(vs.platform, "machine", lambda: "x86_64")
    monkeypatch.setattr(vs, "syscall", lambda number, *args: calls.append((number, args)))
    return calls


def test_a_plain_module_goes_in_by_file_descriptor(tmp_path, syscalls):
    ko = tmp_path / "vcan.ko"
    ko.write_bytes(b"\x7fELF module")
    vs.insert_module(ko)
    [(number, (fd, params, flags))] = syscalls
    assert number == 313 and params.value == b"" and flags.value == 0  # finit_module
    assert isinstance(fd.value, int)


def test_a_compressed_module_goes_in_decompressed(tmp_path, syscalls):
    image = b"\x7fELF module" * 100
    xz = tmp_path / "vcan.ko.xz"
    xz.write_bytes(lzma.compress(image))
    vs.insert_module(xz)
    [(number, (buffer, length, params))] = syscalls
    assert number == 175 and params.value == b""  # init_module
    assert buffer.value == image and length.value == len(image)


def test_unknown_compression_is_refused(tmp_path, syscalls):
    zst = tmp_path / "vcan.ko.zst"
    zst.write_bytes(b"")
    with pytest.raises(vs.SetupError, match="unsupported module compression"):
        vs.insert_module(zst)
    assert syscalls == []


def test_already_loaded_is_fine_other_errors_name_the_file(tmp_path, monkeypatch):
    ko = tmp_path / "vcan.ko"
    ko.write_bytes(b"")
    monkeypatch.setattr(vs.platform, "machine", lambda: "x86_64")
    for err in (errno.EEXIST, errno.EPERM):
        def fail(number, *args, err=err):
            raise OSError(err, "refused")
        monkeypatch.setattr(vs, "syscall", fail)
        if err == errno.EEXIST:
            vs.insert_module(ko)
        else:
            with pytest.raises(vs.SetupError, match=f"inserting {ko} failed: refused"):
                vs.insert_module(ko)


def attributes(data: bytes) -> dict[int, bytes]:
    out = {}
    while data:
        length, kind = struct.unpack_from("=HH", data)
        out[kind] = data[4:length]
        data = data[(length + 3) & ~3:]
    return out


def test_the_create_message_is_rtm_newlink_with_kind_and_queue_length():
    msg = vs.link_message("vcan0", create_kind="vcan", txqueuelen=1000, sequence=7)
    length, kind, flags, seq, port = struct.unpack_from("=IHHII", msg)
    assert (length, kind, seq, port) == (len(msg), 16, 7, 0)
    assert flags == 0x1 | 0x4 | 0x200 | 0x400  # REQUEST ACK EXCL CREATE
    ifinfo = struct.unpack_from("=BxHiII", msg, 16)  # family, type, index, flags, change
    assert ifinfo == (socket.AF_UNSPEC, 0, 0, 0, 0)
    attrs = attributes(msg[32:])
    assert attrs[3] == b"vcan0\0"  # IFLA_IFNAME
    assert struct.unpack("=I", attrs[13]) == (1000,)  # IFLA_TXQLEN
    assert attributes(attrs[18]) == {1: b"vcan\0"}  # IFLA_LINKINFO { IFLA_INFO_KIND }


def test_up_and_down_change_only_the_up_flag():
    for up, if_flags in ((True, 1), (False, 0)):
        msg = vs.link_message("lo", up=up)
        assert struct.unpack_from("=H", msg, 6) == (0x1 | 0x4,)  # no CREATE: an existing link
        assert struct.unpack_from("=II", msg, 24) == (if_flags, 1)  # flags, change IFF_UP
        assert attributes(msg[32:]) == {3: b"lo\0"}


def test_acknowledgements():
    def reply(error: int, seq: int = 1, kind: int = 2) -> bytes:
        return struct.pack("=IHHII", 36, kind, 0, seq, 0) + struct.pack("=i", error) + bytes(16)

    assert vs.ack_error(reply(0), 1) == 0
    assert vs.ack_error(reply(-errno.EEXIST), 1) == errno.EEXIST
    for bad in (reply(0, seq=2), reply(0, kind=16), b"\0" * 8):
        with pytest.raises(ValueError):
            vs.ack_error(bad, 1)


def test_the_command_line_fails_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, str(SETUP_PATH), "load", "--root", str(tmp_path),
                           "vcan"], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 1
    assert proc.stderr.startswith("vcan_setup: error: cannot read ")
    assert proc.stderr.count("\n") == 1 and "modules.dep" in proc.stderr

