"""The files of SecOC authentication: the key file and the freshness file.

Key file: text, one 128-bit key per line as 32 hex digits (``#`` starts a comment, blank
lines are skipped), one or two keys. The first key signs (``bms-sim``); the receiver
accepts a MAC under any of them, so a rotation runs: add the new key as the second line
on the receiver, switch the sender to it (make it the first, or only, line there), then
drop the old key on the receiver. The file must be readable by its owner only: a key file
with any group or other permission bit is refused, as is a symlink's target that is. Keys
may come from systemd credentials instead (``LoadCredential=NAME:PATH`` in the unit; the
file is then ``$CREDENTIALS_DIRECTORY/NAME``, mode 0400 by systemd).

Freshness file: JSON ``{"format": ..., "version": 1, "freshness": {"<data ID>": N}}``,
written atomically (temporary file, fsync, rename, fsync of the directory).
"""

from __future__ import annotations

import contextlib
import json
import os
import stat
import tempfile
from collections.abc import Mapping
from pathlib import Path

from bms_node.can.secoc import FRESHNESS_MAX, KEY_BYTES, MAX_KEYS

MAX_KEY_FILE_BYTES = 4096
MAX_FRESHNESS_FILE_BYTES = 1 << 16
CREDENTIALS_ENV = "CREDENTIALS_DIRECTORY"
FRESHNESS_FORMAT = "bms-node secoc freshness"


class KeyFileError(ValueError):
    """The key file cannot be used; the message names the file (and line)."""


class FreshnessFileError(ValueError):
    """The freshness file cannot be read or written; the message names the file."""


def credential_path(name: str, environ: Mapping[str, str] = os.environ) -> Path:
    """``$CREDENTIALS_DIRECTORY/name`` (systemd ``LoadCredential=``).

    :raises KeyFileError: the variable is not set (not started by systemd with credentials).
    """
    directory = environ.get(CREDENTIALS_ENV)
    if not directory:
        raise KeyFileError(f"systemd credential {name!r}: ${CREDENTIALS_ENV} is not set (the "
                           f"unit needs LoadCredential={name}:PATH)")
    return Path(directory) / name


def load_keys(path: Path) -> tuple[bytes, ...]:
    """The keys of key file ``path`` (first: the signing key). :raises KeyFileError:"""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise KeyFileError(f"{path}: no such key file") from None
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read key file: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{path}: key file is not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(f"{path}: key file is accessible by group or others (mode "
                           f"{stat.S_IMODE(st.st_mode):04o}); chmod 600 it")
    if st.st_size > MAX_KEY_FILE_BYTES:
        raise KeyFileError(f"{path}: key file of {st.st_size} bytes; expected at most "
                           f"{MAX_KEY_FILE_BYTES}")
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"{path}: cannot read key file: {exc}") from None
    keys = []
    for number, line in enumerate(text.splitlines(), 1):
        word = line.split("#", 1)[0].strip()
        if not word:
            continue
        try:
            key = bytes.fromhex(word)
        except ValueError:
            key = b""
        if len(key) != KEY_BYTES:
            raise KeyFileError(f"{path}: line {number}: expected a 128-bit key as "
                               f"{2 * KEY_BYTES} hex digits")
        keys.append(key)
    if not 1 <= len(keys) <= MAX_KEYS:
        raise KeyFileError(f"{path}: {len(keys)} keys; expected 1 or {MAX_KEYS} (during a "
                           "key rotation)")
    return tuple(keys)


def read_freshness(path: Path) -> dict[int, int]:
    """The freshness values per data ID saved in ``path`` ({} if it does not exist).

    :raises FreshnessFileError: unreadable, not a freshness file, or values out of range.
    """
    try:
        with path.open("rb") as fh:
            raw = fh.read(MAX_FRESHNESS_FILE_BYTES + 1)
    except FileNotFoundError:
        return {}
    except OSError as exc:
        raise FreshnessFileError(f"{path}: cannot read freshness file: "
                                 f"{exc.strerror or exc}") from None
    if len(raw) > MAX_FRESHNESS_FILE_BYTES:
        raise FreshnessFileError(f"{path}: freshness file larger than "
                                 f"{MAX_FRESHNESS_FILE_BYTES} bytes")
    try:
        data = json.loads(raw)
        if data["format"] != FRESHNESS_FORMAT or data["version"] != 1:
            raise ValueError("not a bms-node freshness file")
        values = {int(k): v for k, v in data["freshness"].items()}
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise FreshnessFileError(f"{path}: not a freshness file ({exc})") from None
    for data_id, value in values.items():
        if (not 0 <= data_id <= 0xFFFF or isinstance(value, bool) or not isinstance(value, int)
                or not 0 <= value <= FRESHNESS_MAX + 1):
            raise FreshnessFileError(f"{path}: data ID {data_id}: freshness {value!r} out of "
                                     "range")
    return values


def write_freshness(path: Path, values: Mapping[int, int]) -> None:
    """Save ``values`` to ``path`` atomically. :raises FreshnessFileError:"""
    text = json.dumps({"format": FRESHNESS_FORMAT, "version": 1,
                       "freshness": {str(k): int(v) for k, v in sorted(values.items())}})
    directory = path.parent
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=directory)
        try:
            with os.fdopen(fd, "w") as fh:
                fh.write(text + "\n")
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        dir_fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        except OSError:
            pass  # some file systems cannot fsync a directory
        finally:
            os.close(dir_fd)
    except OSError as exc:
        raise FreshnessFileError(f"{path}: cannot write freshness file: "
                                 f"{exc.strerror or exc}") from None

