"""bms-node: battery state-of-charge estimation (DPR model + EKPF) as a SocketCAN service."""

__version__ = "0.1.0"
