"""One module per `vantage` subcommand.

Each module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``.
They are imported lazily so that ``vantage --help`` stays fast and one broken command cannot break the others.
"""
