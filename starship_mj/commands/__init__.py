"""One module per subcommand: ``add_arguments(parser)`` and ``run(args) -> exit code``.

Each is a thin layer over library functions; the library raises typed errors
(:mod:`starship_mj.errors`) and :func:`starship_mj.cli.main` turns them into one line + exit code.
"""
