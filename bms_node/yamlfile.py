"""Read a small YAML file (a node configuration, a cell file, an estimator configuration, a
signal map) with bounded memory, and check the keys of a parsed document.

One error type, one line each, naming the file: missing, not a regular file (a FIFO is
refused, not waited on), unreadable, larger than the bound (a wrong path must not be read
whole), not UTF-8, not YAML. The parser is PyYAML's safe loader with four changes:

- aliases (``*name``) are refused: the files are short and written by hand or by this
  program (which never writes one), and an alias is how a few hundred bytes expand into
  gigabytes (the "billion laughs"); refused, nothing can expand, so there is no bound to tune;
- a key given twice in one mapping is an error naming the key and both lines (PyYAML keeps
  the last silently);
- floats are YAML 1.2's: ``1e-3``, ``.5``, ``-2E+3`` and ``1e400`` (= inf, which the
  loaders' bounds refuse) are numbers, not strings as under YAML 1.1's regular expression;
- an integer longer than :data:`MAX_INT_DIGITS` characters is refused (Python refuses to
  convert more than 4300 digits, with a traceback).

:func:`short` is the bounded ``repr`` every error message quotes a value with.
:class:`KeyChecker` names the file and the dotted key in its errors (cell files, estimator
configurations), raising the caller's error type.
"""

from __future__ import annotations

import os
import re
import reprlib
import stat
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml
from yaml.composer import ComposerError
from yaml.constructor import ConstructorError
from yaml.nodes import MappingNode, Node, ScalarNode

#: Longest integer literal accepted (characters, sign and prefix included).
MAX_INT_DIGITS = 40
#: Longest quotation of a value in an error message (characters).
MAX_QUOTE_CHARS = 80

_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = _REPR.maxlong = MAX_QUOTE_CHARS - 10
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 6
_REPR.maxlevel = 3

#: YAML 1.2 core schema floats (a dot or an exponent; plain integers stay integers).
_FLOAT_12 = re.compile(r"""^(?:[-+]?(?:[0-9]+\.[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?
                           |[-+]?[0-9]+[eE][-+]?[0-9]+
                           |[-+]?\.(?:inf|Inf|INF)
                           |\.(?:nan|NaN|NAN))$""", re.X)
_FLOAT_TAG = "tag:yaml.org,2002:float"
_MERGE_TAG = "tag:yaml.org,2002:merge"


class YamlFileError(ValueError):
    """A YAML file could not be read; the message names the file and what was wrong.

    ``missing``: the file does not exist (a caller may then list what does)."""

    def __init__(self, message: str, missing: bool = False) -> None:
        super().__init__(message)
        self.missing = missing


def short(value: Any) -> str:
    """``repr(value)`` cut to at most :data:`MAX_QUOTE_CHARS` characters (nested containers
    and long strings abbreviated with ``...``)."""
    text = _REPR.repr(value)
    return text if len(text) <= MAX_QUOTE_CHARS else text[:MAX_QUOTE_CHARS - 3] + "..."


class _Loader(yaml.SafeLoader):
    """The safe loader without aliases, duplicate keys and 5000-digit integers, with YAML 1.2
    floats."""

    yaml_implicit_resolvers = {  # noqa: RUF012 - PyYAML's class-level table, copied
        first: [(tag, regexp) for tag, regexp in resolvers if tag != _FLOAT_TAG]
        for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}

    def compose_node(self, parent: Node | None, index: Node | int | None) -> Node:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise ComposerError(None, None, f"alias *{event.anchor[:40]} refused "
                                "(aliases are not accepted in this file: write the value "
                                "out)", event.start_mark)
        return super().compose_node(parent, index)

    def construct_mapping(self, node: MappingNode, deep: bool = False) -> dict[Any, Any]:
        if isinstance(node, MappingNode):
            first_line: dict[Any, int] = {}
            for key_node, _ in node.value:
                if key_node.tag == _MERGE_TAG:
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    seen = key in first_line
                except TypeError:  # unhashable: the safe constructor says so
                    break
                if seen:
                    raise ConstructorError(
                        None, None, f"duplicate key {short(key)} (first on line "
                        f"{first_line[key] + 1})", key_node.start_mark)
                first_line[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep)

    def construct_yaml_int(self, node: ScalarNode) -> int:
        text = self.construct_scalar(node)
        if len(text) > MAX_INT_DIGITS:
            raise ConstructorError(None, None, f"an integer of {len(text)} characters (at most "
                                   f"{MAX_INT_DIGITS})", node.start_mark)
        return super().construct_yaml_int(node)


_Loader.add_implicit_resolver(_FLOAT_TAG, _FLOAT_12, list("-+0123456789."))
_Loader.add_constructor("tag:yaml.org,2002:int", _Loader.construct_yaml_int)


def parse_yaml(text: str) -> Any:
    """The document of ``text`` as :func:`read_yaml` parses it. :raises yaml.YAMLError:"""
    return yaml.load(text, Loader=_Loader)  # a SafeLoader subclass


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """One line: where (1-based line and column) and what."""
    if isinstance(exc, yaml.MarkedYAMLError) and exc.problem_mark is not None:
        mark = exc.problem_mark
        what = "; ".join(part for part in (exc.context, exc.problem) if part)
        return f"line {mark.line + 1}, column {mark.column + 1}: {' '.join(what.split())}"
    return " ".join(str(exc).split())


def read_yaml(path: Path, max_bytes: int, kind: str) -> Any:
    """The parsed YAML document of ``path``, read up to ``max_bytes`` (more: refused as not
    a ``kind``, e.g. "node file"). :raises YamlFileError:"""
    try:
        # O_NONBLOCK: opening a FIFO returns at once (and is then refused) instead of waiting
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        with os.fdopen(fd, "rb") as fh:
            mode = os.fstat(fh.fileno()).st_mode
            if stat.S_ISDIR(mode):
                raise YamlFileError(f"{path}: is a directory, not a {kind}")
            if not stat.S_ISREG(mode):
                raise YamlFileError(f"{path}: not a regular file, not a {kind}")
            raw = fh.read(max_bytes + 1)
        if len(raw) > max_bytes:
            raise YamlFileError(f"{path}: larger than {max_bytes} bytes, not a {kind}")
        return parse_yaml(raw.decode("utf-8"))
    except FileNotFoundError:
        raise YamlFileError(f"{path}: no such file", missing=True) from None
    except IsADirectoryError:
        raise YamlFileError(f"{path}: is a directory, not a {kind}") from None
    except OSError as exc:
        raise YamlFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise YamlFileError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except (ComposerError, ConstructorError) as exc:
        raise YamlFileError(f"{path}: {_yaml_problem(exc)}") from None
    except yaml.YAMLError as exc:
        raise YamlFileError(f"{path}: not valid YAML: {_yaml_problem(exc)}") from None


class KeyChecker:
    """Errors "<source>: key '<dotted key>': <message>" of type ``error``."""

    def __init__(self, source: str, error: type[ValueError]) -> None:
        self.source = source
        self.error = error

    def fail(self, key: str, message: str) -> ValueError:
        """The error to raise for ``key``."""
        return self.error(f"{self.source}: key {short(key)}: {message}")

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
