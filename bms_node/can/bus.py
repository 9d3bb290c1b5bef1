"""Open a python-can bus that only lets the given input IDs through.

On ``socketcan`` the filters are installed in the kernel (``CAN_RAW_FILTER``), so foreign
traffic never reaches Python; other interfaces (``virtual``, ``udp_multicast``) apply the
same filters in python-can.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import can

STANDARD_ID_MASK = 0x7FF


def input_filters(frame_ids: Iterable[int]) -> list[can.typechecking.CanFilterExtended]:
    """Exact-match filters for 11-bit ``frame_ids`` (extended frames excluded)."""
    return [{"can_id": i, "can_mask": STANDARD_ID_MASK, "extended": False}
            for i in sorted(set(frame_ids))]


def open_bus(interface: str, channel: str, receive_ids: Iterable[int] | None = None,
             **kwargs: Any) -> can.BusABC:
    """Open ``channel`` on python-can ``interface``.

    :param receive_ids: the only IDs to receive; ``None`` receives everything (monitors).
    :param kwargs: passed to :class:`can.Bus` (e.g. ``receive_own_messages``).
    :raises can.CanError: the interface or channel cannot be opened.
    """
    filters = input_filters(receive_ids) if receive_ids is not None else None
    return can.Bus(interface=interface, channel=channel, can_filters=filters, **kwargs)
