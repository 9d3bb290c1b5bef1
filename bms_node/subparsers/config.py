"""``bms-node config``: which node.yaml ``bms-node run`` reads; write the default to edit;
where a shipped file is (for ``cantools decode``, the systemd unit, the sandbox)."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

from bms_node import persistence, resources
from bms_node.cli import output_problem
from bms_node.service.config import ENV_CONFIG, SYSTEM_CONFIG, find_config

SHIPPED = {"dbc": resources.dbc_path, "node.yaml": resources.node_yaml_path,
           "cell": resources.cell_path, "unit": resources.unit_file_path,
           "vcan-sandbox": resources.sandbox_path}


def _config(args: argparse.Namespace) -> int:
    if args.path is not None:
        print(SHIPPED[args.path]())
        return 0
    if args.write is None:
        path, origin = find_config(None)
        print(f"{path} ({origin})")
        return 0
    target = args.write
    # lstat: a symlink (dangling too), a FIFO or a device is refused, never written through
    problem = persistence.check_path(target)
    if problem is not None:
        problem = f"{target} {problem}"
    elif os.path.lexists(target) and not args.force:
        problem = f"{target}: exists (--force replaces it)"
    else:
        problem = output_problem(target)
    if problem is None:
        problem = _replace(target, resources.node_yaml_path().read_bytes())
    if problem is not None:
        print(f"bms-node config: --write {problem}", file=sys.stderr)
        return 2
    print(f"wrote {target}: edit it, then `bms-node run --config {target}`")
    return 0


def _replace(path: Path, data: bytes) -> str | None:
    """Write ``data`` to a new file beside ``path`` (mode 0666 less the umask, as a plain
    write would) and rename it over ``path``: what was there is replaced, not written into.
    Returns why not, or None."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        return f"{path}: cannot write: {exc.strerror or exc}"
    return None


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``config``."""
    p = subparsers.add_parser(
        "config", help="show which node.yaml `bms-node run` reads, or write the default",
        description=f"Without options: print the node YAML file `bms-node run` reads without "
        f"--config (${ENV_CONFIG}, else {SYSTEM_CONFIG} if it exists, else the shipped "
        "default) and why. --write FILE: write the shipped default there to edit. "
        "--path NAME: print where a shipped file is.")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--path", choices=SHIPPED,
                      help="print the path of a shipped file (cell: the default cell)")
    what.add_argument("--write", type=Path, metavar="FILE",
                   help="write the default node.yaml to FILE (refused if FILE exists)")
    p.add_argument("--force", action="store_true", help="with --write: replace FILE")
    p.set_defaults(func=_config)
