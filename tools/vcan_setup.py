#!/usr/bin/env python3
"""vcan_setup — kernel modules and network links without kmod or iproute2 (standard library).

tools/vcan-sandbox runs it as root, natively and as init of its User-Mode Linux VM, so that
a minimal system (a container image) needs neither ``modprobe`` nor ``ip``::

    vcan_setup.py load [--root DIR] MODULE...   # modprobe -d DIR -a MODULE...
    vcan_setup.py add-vcan NAME [--txqueuelen N]   # ip link add dev NAME txqueuelen N type vcan
                                                   # && ip link set dev NAME up
    vcan_setup.py up NAME | down NAME             # ip link set dev NAME up|down
    vcan_setup.py vm-init --root DIR --modules M1,M2.. [--txqueuelen N] NAME
                                 # load, then ip link set lo up, then add-vcan: the UML VM's
                                 # set-up in one process (a Python start there takes ~0.4 s)

``load`` reads ``DIR/lib/modules/$(uname -r)/modules.dep`` (shipped by Debian's kernel
packages; depmod writes it) and inserts each module after its dependencies with the
finit_module(2) system call (init_module(2) for an ``.xz`` or ``.gz`` module, decompressed
here); built-in and already loaded modules are skipped. Links are made through rtnetlink.
Errors: one line on stderr, exit status 1.
"""

from __future__ import annotations

import argparse
import ctypes
import errno
import gzip
import lzma
import os
import platform
import socket
import struct
import sys
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

# (finit_module, init_module) system call numbers
SYSCALLS = {"x86_64": (313, 175), "aarch64": (273, 105)}
DECOMPRESS: dict[str, Callable[[bytes], bytes]] = {".xz": lzma.decompress,
                                                   ".gz": gzip.decompress}

# linux/netlink.h, linux/rtnetlink.h, linux/if_link.h, linux/if.h
NLMSG_ERROR = 2
RTM_NEWLINK = 16
NLM_F_REQUEST, NLM_F_ACK, NLM_F_EXCL, NLM_F_CREATE = 0x1, 0x4, 0x200, 0x400
IFLA_IFNAME, IFLA_TXQLEN, IFLA_LINKINFO = 3, 13, 18
IFLA_INFO_KIND = 1
IFF_UP = 0x1
NLMSGHDR = struct.Struct("=IHHII")  # length, type, flags, sequence, port id
IFINFOMSG = struct.Struct("=BxHiII")  # family, device type, index, flags, change mask
NLMSGERR = struct.Struct("=i")  # 0 (an ACK) or -errno, before the request's header


class SetupError(Exception):
    """What went wrong, as one line for the user."""


# --- kernel modules ------------------------------------------------------------------------

def module_name(path: str) -> str:
    """The kernel's name of a module file or module (``kernel/net/can/can-raw.ko.xz`` and
    ``can-raw`` → ``can_raw``)."""
    name = path.rsplit("/", 1)[-1]
    name = name.split(".ko", 1)[0]
    return name.replace("-", "_")


def read_modules_dep(text: str) -> dict[str, list[str]]:
    """modules.dep as {module name: [its file, then its dependencies' files]}; depmod lists
    every dependency, direct or not, each before the ones it needs."""
    deps: dict[str, list[str]] = {}
    for line in text.splitlines():
        if ":" not in line:
            continue
        module, needs = line.split(":", 1)
        deps[module_name(module)] = [module.strip(), *needs.split()]
    return deps


def read_builtin(text: str) -> set[str]:
    """Names of the modules built into the kernel (modules.builtin: one file a line)."""
    return {module_name(line.strip()) for line in text.splitlines() if line.strip()}


def loaded_modules(proc_modules: str = "/proc/modules") -> set[str]:
    """Names of the modules the running kernel has loaded (none if it has no module support)."""
    try:
        text = Path(proc_modules).read_text()
    except FileNotFoundError:
        return set()
    return {line.split(maxsplit=1)[0] for line in text.splitlines() if line.strip()}


def load_order(deps: dict[str, list[str]], builtin: set[str], loaded: set[str],
               wanted: Iterable[str]) -> list[str]:
    """Module files to insert, relative to the modules directory, each after everything it
    needs, none twice; built-in and loaded modules left out. SetupError for an unknown name."""
    order: list[str] = []
    done = set(loaded)
    for want in wanted:
        name = module_name(want)
        if name in builtin or name in done:
            continue
        if name not in deps:
            raise SetupError(f"kernel module {want!r} is neither built in nor in modules.dep")
        own, *needs = deps[name]
        for file in [*reversed(needs), own]:
            dep = module_name(file)
            if dep not in done and dep not in builtin:
                order.append(file)
                done.add(dep)
    return order


def syscall(number: int, *args: object) -> None:
    """Make a system call; OSError with errno if it fails."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.syscall(ctypes.c_long(number), *args) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def insert_module(path: Path) -> None:
    """Insert one module file (no parameters); a module already loaded is not an error."""
    numbers = SYSCALLS.get(platform.machine())
    if numbers is None:
        raise SetupError(f"loading modules on {platform.machine()} is not supported here: "
                         "use modprobe (kmod)")
    finit_module, init_module = numbers
    try:
        if path.suffix in DECOMPRESS:
            image = DECOMPRESS[path.suffix](path.read_bytes())
            syscall(init_module, ctypes.c_char_p(image), ctypes.c_ulong(len(image)),
                    ctypes.c_char_p(b""))
        elif path.suffix == ".ko":
            fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
            try:
                syscall(finit_module, ctypes.c_int(fd), ctypes.c_char_p(b""), ctypes.c_int(0))
            finally:
                os.close(fd)
        else:
            raise SetupError(f"{path}: unsupported module compression (only .ko, .ko.xz, .ko.gz)")
    except OSError as exc:
        if exc.errno != errno.EEXIST:
            raise SetupError(f"inserting {path} failed: {exc.strerror}") from exc


def load_modules(root: Path, wanted: Sequence[str]) -> list[str]:
    """``modprobe -d root -a wanted``: insert the modules and what they need; returns the
    files inserted (relative to the running kernel's modules directory under ``root``)."""
    moddir = root / "lib" / "modules" / os.uname().release
    try:
        deps = read_modules_dep((moddir / "modules.dep").read_text())
    except OSError as exc:
        raise SetupError(f"cannot read {moddir / 'modules.dep'}: {exc.strerror}") from exc
    builtin_file = moddir / "modules.builtin"
    builtin = read_builtin(builtin_file.read_text()) if builtin_file.exists() else set()
    order = load_order(deps, builtin, loaded_modules(), wanted)
    for file in order:
        insert_module(moddir / file)
    return order


# --- network links (rtnetlink) -------------------------------------------------------------

def attribute(kind: int, payload: bytes) -> bytes:
    """One netlink attribute (type-length-value), padded to 4 bytes."""
    length = 4 + len(payload)
    return struct.pack("=HH", length, kind) + payload + bytes(-length % 4)


def link_message(name: str, *, create_kind: str | None = None, txqueuelen: int | None = None,
                 up: bool | None = None, sequence: int = 1) -> bytes:
    """An RTM_NEWLINK request for link ``name``: create it of ``create_kind`` (failing if it
    exists), set its transmit queue length (frames), bring it up or down."""
    flags = NLM_F_REQUEST | NLM_F_ACK
    if create_kind is not None:
        flags |= NLM_F_CREATE | NLM_F_EXCL
    attrs = attribute(IFLA_IFNAME, name.encode() + b"\0")
    if txqueuelen is not None:
        attrs += attribute(IFLA_TXQLEN, struct.pack("=I", txqueuelen))
    if create_kind is not None:
        attrs += attribute(IFLA_LINKINFO,
                           attribute(IFLA_INFO_KIND, create_kind.encode() + b"\0"))
    change = 0 if up is None else IFF_UP
    info = IFINFOMSG.pack(socket.AF_UNSPEC, 0, 0, IFF_UP if up else 0, change)
    length = NLMSGHDR.size + len(info) + len(attrs)
    return NLMSGHDR.pack(length, RTM_NEWLINK, flags, sequence, 0) + info + attrs


def ack_error(reply: bytes, sequence: int) -> int:
    """The errno a netlink reply reports for request ``sequence`` (0: done). ValueError if it
    is no acknowledgement of that request."""
    if len(reply) < NLMSGHDR.size + NLMSGERR.size:
        raise ValueError(f"short netlink reply ({len(reply)} bytes)")
    _, kind, _, seq, _ = NLMSGHDR.unpack_from(reply)
    if kind != NLMSG_ERROR or seq != sequence:
        raise ValueError(f"unexpected netlink reply (type {kind}, sequence {seq})")
    (error,) = NLMSGERR.unpack_from(reply, NLMSGHDR.size)
    return -error


def request(message: bytes, what: str) -> None:
    """Send one rtnetlink request and wait for its acknowledgement; SetupError naming
    ``what`` if the kernel refuses it."""
    (sequence,) = struct.unpack_from("=I", message, 8)
    with socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, socket.NETLINK_ROUTE) as sock:
        sock.settimeout(5.0)
        sock.sendto(message, (0, 0))
        err = ack_error(sock.recv(65536), sequence)
    if err:
        raise SetupError(f"{what} failed: {os.strerror(err)}")


def add_vcan(name: str, txqueuelen: int) -> None:
    """``ip link add dev NAME txqueuelen N type vcan`` and bring it up."""
    request(link_message(name, create_kind="vcan", txqueuelen=txqueuelen),
            f"ip link add dev {name} type vcan")
    set_up(name, True)


def set_up(name: str, up: bool) -> None:
    """``ip link set dev NAME up`` (or ``down``)."""
    request(link_message(name, up=up), f"ip link set dev {name} {'up' if up else 'down'}")


# --- command line --------------------------------------------------------------------------

def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="vcan_setup.py", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    load = sub.add_parser("load", help="insert kernel modules and their dependencies")
    load.add_argument("--root", type=Path, default=Path("/"),
                      help="file system whose lib/modules/ to use (modprobe -d)")
    load.add_argument("modules", nargs="+", metavar="MODULE")
    vcan = sub.add_parser("add-vcan", help="create a vcan link and bring it up")
    vcan.add_argument("name")
    vcan.add_argument("--txqueuelen", type=int, default=1000, help="frames (default 1000)")
    for state in ("up", "down"):
        sub.add_parser(state, help=f"set a link {state}").add_argument("name")
    init = sub.add_parser("vm-init", help="load modules, bring lo up, add a vcan link")
    init.add_argument("--root", type=Path, required=True)
    init.add_argument("--modules", required=True, help="comma-separated")
    init.add_argument("--txqueuelen", type=int, default=1000, help="frames (default 1000)")
    init.add_argument("name")
    args = parser.parse_args(argv)
    try:
        if args.command == "load":
            load_modules(args.root, args.modules)
        elif args.command == "add-vcan":
            add_vcan(args.name, args.txqueuelen)
        elif args.command == "vm-init":
            load_modules(args.root, args.modules.split(","))
            set_up("lo", True)
            add_vcan(args.name, args.txqueuelen)
        else:
            set_up(args.name, args.command == "up")
    except (SetupError, OSError, ValueError) as exc:  # OSError: no netlink, a timeout, ...
        print(f"vcan_setup: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
