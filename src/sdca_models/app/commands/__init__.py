"""One module per ``sdca`` subcommand, each with ``register(subparsers)``."""
