"""Read a small YAML file (a node configuration, a signal map) with bounded memory, and
check the keys of a parsed document.

One error type, one line each, naming the file: missing, unreadable, larger than the bound
(a wrong path must not be read whole), not UTF-8, not YAML. Callers check the file type
first (a FIFO would block the open) and re-raise the message as their own error.
:class:`KeyChecker` names the file and the dotted key in its errors (cell files,
estimator configurations), raising the caller's error type.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml


class YamlFileError(ValueError):
    """A YAML file could not be read; the message names the file and what was wrong."""


def read_yaml(path: Path, max_bytes: int, kind: str) -> Any:
    """The parsed YAML document of ``path``, read up to ``max_bytes`` (more: refused as not
    a ``kind``, e.g. "node file"). :raises YamlFileError:"""
    try:
        with path.open("rb") as fh:
            raw = fh.read(max_bytes + 1)
        if len(raw) > max_bytes:
            raise YamlFileError(f"{path}: larger than {max_bytes} bytes, not a {kind}")
        return yaml.safe_load(raw.decode("utf-8"))
    except FileNotFoundError:
        raise YamlFileError(f"{path}: no such file") from None
    except OSError as exc:
        raise YamlFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise YamlFileError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except yaml.YAMLError as exc:
        raise YamlFileError(f"{path}: not valid YAML: {' '.join(str(exc).split())}") from None


class KeyChecker:
    """Errors "<source>: key '<dotted key>': <message>" of type ``error``."""

    def __init__(self, source: str, error: type[ValueError]) -> None:
        self.source = source
        self.error = error

    def fail(self, key: str, message: str) -> ValueError:
        """The error to raise for ``key``."""
        return self.error(f"{self.source}: key {key!r}: {message}")

    def mapping(self, data: Any, key: str, keys: tuple[str, ...],
                optional: tuple[str, ...] = ()) -> Mapping[str, Any]:
        """``data`` (the section ``key``, "" for the top level) as a mapping holding every
        one of ``keys`` and nothing but those and ``optional``."""
        if not isinstance(data, Mapping):
            raise self.fail(key or "<top level>",
                            f"expected a mapping, got {type(data).__name__}")
        prefix = f"{key}." if key else ""
        for name in keys:
            if name not in data:
                raise self.fail(prefix + name, "missing")
        for name in data:
            if name not in keys and name not in optional:
                allowed = ", ".join((*keys, *optional))
                raise self.fail(prefix + str(name), f"unknown key (allowed: {allowed})")
        return data
