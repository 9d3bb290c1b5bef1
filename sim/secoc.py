"""``bms-sim --key-file``: the pack node's sender side of SecOC authentication.

Each PACK_Measurement and PACK_CellVoltage frame goes out as its secured CAN FD frame
(:mod:`bms_node.can.secoc`: PDU, truncated freshness, truncated AES-CMAC with the key
file's first key); the simulation-only truth frames stay plain. The freshness counters
live in the sender's own freshness file: before a counter passes what the file says,
:data:`RESERVE` more values are reserved there (written first), so after a crash the
sender resumes beyond every value it may have used (a jump of at most :data:`RESERVE`,
within the receiver's window) and never signs a freshness value twice; a clean stop
saves the exact next values.
"""

from __future__ import annotations

import logging
from pathlib import Path

import can

from bms_node.can.codec import BmsCodec
from bms_node.can.secoc import Signer
from bms_node.can.secoc_files import load_keys, read_freshness, write_freshness
from bms_node.service.auth import SECURED_MESSAGES, secured_pdu

log = logging.getLogger("bms_node.sim")
RESERVE = 10_000  # freshness values reserved in the file ahead of use, per data ID


class SecuredSender:
    """Turns the codec's input frames into secured frames (module docstring).

    :raises KeyFileError, FreshnessFileError, DbcError: one line naming the file.
    """

    def __init__(self, codec: BmsCodec, key_file: Path, freshness_file: Path) -> None:
        keys = load_keys(key_file)
        self.path = freshness_file
        self._pdus = {}
        for secured, authentic in SECURED_MESSAGES.items():
            if authentic in {m.name for m in codec.db.messages}:
                authentic_id = codec.db.get_message_by_name(authentic).frame_id
                self._pdus[authentic_id] = secured_pdu(codec.db, codec.path, secured,
                                                       authentic_id)
        self._signer = Signer(keys[0], read_freshness(freshness_file))
        self._reserved = self._signer.state()
        self._reserve()
        log.info("signing %s with the first key of %s; freshness from %s",
                 ", ".join(p.name for p in self._pdus.values()), key_file, freshness_file)

    def secure(self, frame: can.Message) -> can.Message:
        """The secured frame of an input frame; any other frame unchanged."""
        pdu = self._pdus.get(frame.arbitration_id)
        if pdu is None:
            return frame
        if self._signer.next_freshness(pdu.data_id) >= self._reserved.get(pdu.data_id, 1):
            self._reserve()
        return can.Message(arbitration_id=pdu.frame_id, is_extended_id=False, is_fd=True,
                           bitrate_switch=True,
                           data=self._signer.secure(pdu.data_id, frame.data),
                           timestamp=frame.timestamp)

    def close(self) -> None:
        """Save the exact next freshness values (a clean stop)."""
        write_freshness(self.path, self._signer.state())

    def _reserve(self) -> None:
        reserved = {d.data_id: self._signer.next_freshness(d.data_id) + RESERVE
                    for d in self._pdus.values()}
        write_freshness(self.path, reserved)
        self._reserved = reserved
