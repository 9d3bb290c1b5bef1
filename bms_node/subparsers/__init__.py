"""One module per ``bms-node`` subcommand; each exposes ``add_subparser(subparsers)``."""
