"""Where evaluation input comes from: a simulated profile or a recorded file.

:func:`load_recording` is the single entry point. Files: the project's recording CSV
(``time_s,current_a,voltage_v[,...]``, also ``.csv.gz``; see :mod:`bms_node.recording`)
or any CAN log python-can reads (:mod:`bms_node.io.canlog`: ``.asc``, ``.blf``, ``.trc``,
``.log``, python-can's ``.csv``, ...), decoded with ``dbc/bms.dbc`` or a signal map.
"""

from __future__ import annotations

from pathlib import Path

from bms_node.can.codec import BmsCodec
from bms_node.can.signal_map import MappedInput, SignalMap
from bms_node.io.canlog import LOG_SUFFIXES, log_suffix, read_log
from bms_node.recording import Recording, RecordingError, is_csv, open_text, read_csv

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
    if is_csv(path) and not is_python_can_csv(path):
        if signal_map is not None:
            raise RecordingError(f"{path}: a recording CSV (time_s,current_a,voltage_v: one "
                                 "cell, charge-positive) takes no signal map; the map is for "
                                 "CAN logs")
        return read_csv(path)
    if log_suffix(path) is None:
        raise RecordingError(f"{path}: unsupported input format {path.suffix!r} (supported: "
                             f"the recording .csv/.csv.gz, and CAN logs "
                             f"{', '.join(LOG_SUFFIXES)}, also .gz-compressed)")
    if signal_map is not None:
        return read_log(path, decoder=MappedInput(signal_map, dbc))
    return read_log(path, BmsCodec(dbc))
