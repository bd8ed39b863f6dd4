"""One module per `mhit` subcommand; each defines `add_arguments(parser)` and `run(args) -> int`."""
