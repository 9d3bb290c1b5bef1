"""Where evaluation input comes from: a simulated profile or a recorded file.

:func:`load_recording` is the single entry point. Files: the project's recording CSV
(``time_s,current_a,voltage_v[,...]``, also ``.csv.gz``; see :mod:`bms_node.recording`)
or any CAN log python-can reads (:mod:`bms_node.io.canlog`: ``.asc``, ``.blf``, ``.trc``,
``.log``, python-can's ``.csv``, ...), decoded with ``dbc/bms.dbc`` or a signal map.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from bms_node.can.codec import BmsCodec
from bms_node.can.signal_map import MappedInput, SignalMap
from bms_node.io.canlog import LOG_SUFFIXES, log_suffix, read_log
from bms_node.recording import (
    Recording,
    RecordingError,
    is_csv,
    iter_csv,
    open_text,
    read_csv,
)

PROFILE_PREFIX = "profile:"
#: first header fields of python-can's CSV log (the project CSV starts with time_s)
PYTHON_CAN_CSV_HEADER = "timestamp,arbitration_id"


def is_python_can_csv(path: Path) -> bool:
    """True if the CSV's header is python-can's log header, not the recording CSV's."""
    try:
        with open_text(path) as fh:
            return fh.readline(4096).replace(" ", "").startswith(PYTHON_CAN_CSV_HEADER)
    except (OSError, UnicodeDecodeError, EOFError):
        return False  # read_csv then names the problem


def load_recording(source: str | Path, *, soc0_true: float | None = None, seed: int = 0,
                   noise: bool = True, dbc: str | Path | None = None,
                   signal_map: SignalMap | None = None) -> Recording:
    """A recording from ``profile:NAME`` (simulated by ``sim`` with the cell starting at
    ``soc0_true``, sensor noise seeded by ``seed``) or from a file (by suffix and, for
    ``.csv``, header). CAN logs are decoded with ``signal_map`` (its DBC, or ``dbc``) or
    else with ``dbc`` (default ``dbc/bms.dbc``).

    :raises RecordingError: naming the source.
    :raises SignalMapError, DbcError: the map or the DBC is unusable (configuration).
    """
    text = str(source)
    if text.startswith(PROFILE_PREFIX):
        name = text[len(PROFILE_PREFIX):]
        from sim import scenario  # the simulator is only needed for simulated profiles

        try:
            return scenario.make_recording(name, soc0=soc0_true, seed=seed, noise=noise)
        except (KeyError, ValueError) as exc:
            raise RecordingError(f"profile {name!r}: {exc}") from None
    path = Path(source)
    if _is_recording_csv(path, signal_map):
        return read_csv(path)
    if log_suffix(path) is None:
        raise RecordingError(f"{path}: unsupported input format {path.suffix!r} (supported: "
                             f"the recording .csv/.csv.gz, and CAN logs "
                             f"{', '.join(LOG_SUFFIXES)}, also .gz-compressed)")
    if signal_map is not None:
        return read_log(path, decoder=MappedInput(signal_map, dbc))
    return read_log(path, BmsCodec(dbc))


def _is_recording_csv(path: Path, signal_map: SignalMap | None) -> bool:
    """True for the project's recording CSV (not python-can's).

    :raises RecordingError: a recording CSV with a signal map.
    """
    if not is_csv(path) or is_python_can_csv(path):
        return False
    if signal_map is not None:
        raise RecordingError(f"{path}: a recording CSV (time_s,current_a,voltage_v: one "
                             "cell, charge-positive) takes no signal map; the map is for "
                             "CAN logs")
    return True


class Pieces:
    """A recording as consecutive pieces (each a :class:`Recording`), read anew each time
    it is iterated."""

    def __init__(self, read: Callable[[], Iterator[Recording]]) -> None:
        self._read = read

    def __iter__(self) -> Iterator[Recording]:
        return self._read()

    def whole(self) -> Recording:
        """The pieces as one recording."""
        pieces = list(self)
        if len(pieces) == 1:
            return pieces[0]
        columns: dict[str, Any] = {
            f.name: None if getattr(pieces[0], f.name) is None else
            np.concatenate([getattr(p, f.name) for p in pieces])
            for f in dataclasses.fields(Recording) if f.name != "source"}
        return Recording(**columns, source=pieces[0].source)


def open_recording(source: str | Path, *, soc0_true: float | None = None, seed: int = 0,
                   noise: bool = True, dbc: str | Path | None = None,
                   signal_map: SignalMap | None = None) -> Pieces:
    """:func:`load_recording`'s recording as :class:`Pieces`: a recording CSV streamed
    from its file (:func:`~bms_node.recording.iter_csv`: memory of a piece, whatever its
    length), anything else loaded once (errors then, not on iteration) and given whole.

    :raises RecordingError, SignalMapError, DbcError: as :func:`load_recording` (a
    recording CSV's rows: while iterating).
    """
    text = str(source)
    if not text.startswith(PROFILE_PREFIX) and _is_recording_csv(Path(source), signal_map):
        return Pieces(lambda: iter_csv(source))
    recording = load_recording(source, soc0_true=soc0_true, seed=seed, noise=noise, dbc=dbc,
                               signal_map=signal_map)
    return Pieces(lambda: iter((recording,)))
