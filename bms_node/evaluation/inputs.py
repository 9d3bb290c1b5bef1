"""Where evaluation input comes from: a simulated profile or a recorded file.

:func:`load_recording` is the single entry point; file formats are chosen by suffix from
:data:`READERS` (add a reader there to support a new format).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from bms_node.io.candump import read_candump
from bms_node.recording import Recording, RecordingError, is_csv, read_csv

PROFILE_PREFIX = "profile:"
#: ``.log``: a candump ``-L`` log of the bus (measurement frames, plus truth frames if any).
READERS: dict[str, Callable[[Path], Recording]] = {".csv": read_csv, ".csv.gz": read_csv,
                                                   ".log": read_candump}


def load_recording(source: str | Path, *, soc0_true: float | None = None, seed: int = 0,
                   noise: bool = True) -> Recording:
    """A recording from ``profile:NAME`` (simulated by ``sim`` with the cell starting at
    ``soc0_true``, sensor noise seeded by ``seed``) or from a file (by suffix, see
    :data:`READERS`). Raises :class:`RecordingError` naming the source."""
    text = str(source)
    if text.startswith(PROFILE_PREFIX):
        name = text[len(PROFILE_PREFIX):]
        from sim import scenario  # the simulator is only needed for simulated profiles

        try:
            return scenario.make_recording(name, soc0=soc0_true, seed=seed, noise=noise)
        except (KeyError, ValueError) as exc:
            raise RecordingError(f"profile {name!r}: {exc}") from None
    path = Path(source)
    suffix = "".join(path.suffixes[-2:]).lower() if is_csv(path) else path.suffix.lower()
    reader = READERS.get(suffix)
    if reader is None:
        raise RecordingError(f"{path}: unsupported input format {path.suffix!r} "
                             f"(supported: {', '.join(sorted(READERS))})")
    return reader(path)
