"""The bus edge: E2E protection, frame codec around the DBC, bus opening with kernel filters.

Data path: ``bus`` (open, filter) → ``codec`` (E2E check, decode to SI units) → service →
``codec`` (encode, E2E protect) → ``bus``.
"""

from bms_node.can.codec import (
    BmsCodec,
    DiagnosticsOut,
    EstimateOut,
    FrameError,
    Measurement,
    Status,
    Truth,
    default_dbc_path,
)

__all__ = [
    "BmsCodec",
    "DiagnosticsOut",
    "EstimateOut",
    "FrameError",
    "Measurement",
    "Status",
    "Truth",
    "default_dbc_path",
]
