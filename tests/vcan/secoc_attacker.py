"""An attacker on the bus with only the public DBC: CRC-valid forged pack frames.

    python secoc_attacker.py CHANNEL DURATION_S RATE_HZ CELLS

Each period: a plain PACK_Measurement (-100 A, E2E CRC and alive counter right) and its
PACK_CellVoltage frames, and the same PDUs as secured CAN FD frames with a freshness value
just ahead of any the pack could have sent and a guessed (random) MAC. Prints the number of
frames sent per kind at the end.
"""

import os
import sys
import time

import can

from bms_node.can.bus import open_bus, send
from bms_node.can.codec import Measurement
from bms_node.can.pack_codec import PackCodec


def main() -> int:
    channel, duration_s, rate_hz, cells = (sys.argv[1], float(sys.argv[2]),
                                           float(sys.argv[3]), int(sys.argv[4]))
    codec = PackCodec(cells)
    secured = {codec.frame_id("PACK_Measurement"): codec.db.get_message_by_name(
        "PACK_MeasurementSec").frame_id, codec.frame_id("PACK_CellVoltage"):
        codec.db.get_message_by_name("PACK_CellVoltageSec").frame_id}
    bus = open_bus("socketcan", channel, receive_ids=[], fd=True)
    plain = forged = 0
    t0 = time.monotonic()
    k = 0
    try:
        while time.monotonic() - t0 < duration_s:
            counter = k % 15
            frames = [codec.encode_measurement(Measurement(counter, -100.0, 3.25 * cells)),
                      *codec.encode_cell_voltages(counter, [3.25] * cells)]
            for f in frames:
                send(bus, f, timeout_s=1.0)
                plain += 1
                data = bytes(f.data) + (1000 + k).to_bytes(4, "little") + os.urandom(8)
                send(bus, can.Message(arbitration_id=secured[f.arbitration_id],
                                      is_extended_id=False, is_fd=True, data=data),
                     timeout_s=1.0)
                forged += 1
            k += 1
            time.sleep(max(0.0, t0 + k / rate_hz - time.monotonic()))
    finally:
        bus.shutdown()
    print(f"plain {plain} forged {forged}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
