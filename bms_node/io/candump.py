"""Read a candump ``-L`` log (can-utils) into a :class:`~bms_node.recording.Recording`.

Frames are read with python-can's :class:`can.CanutilsLogReader`. PACK_Measurement frames
are accepted exactly as the daemon accepts them (:class:`bms_node.service.rx.InputValidator`:
length, E2E CRC, alive counter, value range), and time comes from the same place as the
daemon's Δt: alive-counter steps × the sample period, not the log's timestamps. So
``bms-node evaluate`` on a log and a daemon fed the log by ``canplayer`` see the same
samples with the same Δt. SIM_Truth frames, where present, give ``soc_true`` and
``up_true_v`` (matched by alive counter to the measurement just before them); if the log
ends between a measurement and its truth frame, that last measurement is dropped.
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import can
import numpy as np

from bms_node.can.codec import MEASUREMENT, TRUTH, BmsCodec, FrameError
from bms_node.recording import Recording, RecordingError
from bms_node.service.config import InputLimits
from bms_node.service.rx import InputValidator


def read_candump(path: str | Path, codec: BmsCodec | None = None,
                 sample_period_s: float = 0.1, limits: InputLimits | None = None,
                 max_counter_jump: int = 3) -> Recording:
    """Decode the measurement (and truth) frames of candump log ``path``.

    :raises RecordingError: no such file, a line that is not candump ``-L`` format, or no
        valid measurement frame; the message names the file.
    """
    path = Path(path)
    codec = codec or BmsCodec()
    validator = InputValidator(codec, limits or InputLimits(), max_counter_jump)
    meas_id, truth_id = codec.frame_id(MEASUREMENT), codec.frame_id(TRUTH)
    periods, current, voltage, soc_true, up_true = [], [], [], [], []
    rejected: Counter = Counter()
    last_counter = None
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    try:
        for frame in can.CanutilsLogReader(path):
            if frame.arbitration_id == meas_id and not frame.is_extended_id:
                try:
                    sample, steps = validator.accept(frame)
                except FrameError as exc:
                    rejected[exc.reason] += 1
                    continue
                periods.append(steps)
                current.append(sample.current_a)
                voltage.append(sample.voltage_v)
                soc_true.append(math.nan)
                up_true.append(math.nan)
                last_counter = sample.counter
            elif frame.arbitration_id == truth_id and current and not frame.is_extended_id:
                try:
                    truth = codec.decode_truth(frame)
                except FrameError:
                    continue
                if truth.counter == last_counter:
                    soc_true[-1], up_true[-1] = truth.soc, truth.up_v
    except (ValueError, IndexError) as exc:
        raise RecordingError(f"{path}: not a candump -L log: {exc}") from None
    if not current:
        raise RecordingError(f"{path}: no valid {MEASUREMENT} frame (0x{meas_id:X}); "
                             f"rejected: {dict(rejected) or 'none'}")
    soc, up = np.array(soc_true), np.array(up_true)
    n = len(current)
    missing = np.flatnonzero(np.isnan(soc))
    if 0 < missing.size < n and (missing == np.arange(n - missing.size, n)).all():
        n -= missing.size  # the log ends between a measurement and its truth frame
    has_truth = not np.isnan(soc[:n]).any()
    time_s = (np.cumsum(periods[:n]) - periods[0]) * sample_period_s
    return Recording(time_s, np.array(current[:n]), np.array(voltage[:n]),
                     soc[:n] if has_truth else None, up[:n] if has_truth else None,
                     source=str(path))
