"""The bms-node daemon: configuration, input checks, status, the 10 Hz node, logging."""
