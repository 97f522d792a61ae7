"""One module per ``companion`` sub-command: ``add_arguments(parser)`` and ``run(args) -> int``."""
