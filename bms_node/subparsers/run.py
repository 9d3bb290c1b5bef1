"""``bms-node run``: the SOC estimator daemon on a CAN bus."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import can

from bms_node.can.bus import BusConfigError
from bms_node.can.codec import DbcError
from bms_node.persistence import StateFileForeign, StateFileLocked
from bms_node.service.config import (
    ENV_CONFIG,
    SYSTEM_CONFIG,
    ConfigError,
    find_config,
    load_config,
    with_overrides,
)
from bms_node.service.logs import setup_logging

if TYPE_CHECKING:  # imported where used, in _run
    from bms_node.estimation.kernel import PackEstimator

log = logging.getLogger("bms_node.run")
EXIT_CONFIG = 78  # EX_CONFIG (sysexits.h); the unit's RestartPreventExitStatus= names it


def _run(args: argparse.Namespace) -> int:
    path, origin = find_config(args.config)
    try:
        cfg = with_overrides(
            load_config(path), interface=args.interface, channel=args.channel,
            cell=args.cell, dbc=args.dbc, estimator=args.estimator,
            initial_soc=args.initial_soc, seed=args.seed, log_level=args.log_level,
            state_file=args.state_file, signal_map=args.signal_map)
    except ConfigError as exc:
        chosen = "" if origin == "--config" else f" (configuration from {origin})"
        print(f"bms-node run: {exc}{chosen}", file=sys.stderr)
        return EXIT_CONFIG
    setup_logging(cfg.log_level)

    from bms_node.estimation import load_config as load_estimator
    from bms_node.estimation.kernel import PackEstimator
    from bms_node.model.cell import CellFileError, load_cell
    from bms_node.service.collector import IdleCollector
    from bms_node.service.daemon import Daemon

    try:
        cell = load_cell(cfg.cell)
        pack = cfg.pack

        def build() -> PackEstimator:  # one cell: a pack of one
            return PackEstimator(load_estimator(cfg.estimator), cell,
                                 1 if pack is None else pack.cells, soc0=cfg.initial_soc,
                                 seed=cfg.seed,
                                 capacity_factors=None if pack is None else pack.capacity_factors,
                                 resistance_factors=None if pack is None
                                 else pack.resistance_factors)
        daemon = Daemon(cfg, build, IdleCollector())
    except DbcError as exc:
        log.error("%s: key 'dbc' (--dbc): %s", cfg.source, exc)
        return EXIT_CONFIG
    except (CellFileError, ValueError, OSError) as exc:
        log.error("%s", " ".join(str(exc).split()))
        return EXIT_CONFIG
    try:
        return daemon.run()
    except (StateFileForeign, StateFileLocked) as exc:  # another daemon's, or not ours
        log.error("%s (%s: key 'state_file')", exc, cfg.source)
        return EXIT_CONFIG
    except BusConfigError as exc:  # retrying cannot help: keep systemd from restarting
        log.error("%s: bus.interface/bus.channel (--interface/--channel) %s %s: %s",
                  cfg.source, cfg.bus.interface, cfg.bus.channel, exc)
        return EXIT_CONFIG
    except (can.CanError, OSError) as exc:
        log.error("bus %s %s: %s", cfg.bus.interface, cfg.bus.channel, exc)
        return 1


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``run``."""
    p = subparsers.add_parser(
        "run", help="run the SOC estimator daemon on a CAN bus",
        description="Read PACK_Measurement frames, step the estimator once per sample "
        "(Δt from the sample's alive counter), publish BMS_SOC/BMS_Model/BMS_Diag/"
        "BMS_DiagRx frames. Flags override the YAML file. Exit status: 0 on SIGINT/SIGTERM, "
        f"{EXIT_CONFIG} on a configuration error (including an unknown or unavailable "
        "interface and a SocketCAN interface that does not exist), 1 if the bus cannot be "
        "opened for another reason (worth a restart).")
    p.add_argument("--config", type=Path,
                   help=f"node YAML file (default: ${ENV_CONFIG}, else {SYSTEM_CONFIG} if it "
                   "exists, else the shipped default; `bms-node config` says which)")
    p.add_argument("--interface", help="python-can interface (socketcan, virtual, ...)")
    p.add_argument("--channel", help="bus channel (vcan0, can0, ...)")
    p.add_argument("--cell", help="cell parameter YAML, or a shipped cell's name")
    p.add_argument("--dbc", help="DBC file, or a shipped DBC's name (the BMS frames; the "
                   "input too without a signal map)")
    p.add_argument("--signal-map", type=Path,
                   help="read pack current and voltage from the vehicle's own DBC "
                   "(docs/guide/signal-map.md; default: the YAML's signal_map, else "
                   "PACK_Measurement)")
    p.add_argument("--estimator", help="estimator configuration name or YAML path")
    p.add_argument("--initial-soc", type=float,
                   help="initial SOC estimate, fraction 0..1 (default: from first voltage)")
    p.add_argument("--seed", type=int, help="estimator random seed")
    p.add_argument("--state-file", type=Path,
                   help="estimator state file: restored at start, saved atomically at least "
                   "once per second of measurement time and at exit (default: the YAML's "
                   "state_file)")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"))
    p.set_defaults(func=_run)
