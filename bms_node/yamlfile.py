"""Read a small YAML file (a node configuration, a signal map) with bounded memory.

One error type, one line each, naming the file: missing, unreadable, larger than the bound
(a wrong path must not be read whole), not UTF-8, not YAML. Callers check the file type
first (a FIFO would block the open) and re-raise the message as their own error.
"""

from __future__ import annotations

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
