"""The command line `prt` (docs/cli.md): the parser and the dispatch (parser.py),
the commands (commands.py) and the worker processes of `bake --workers`
(workers.py).  cli.py, at the top of the package, is the entry point of both ways
in: Blender's `prt` command and `python cli.py`."""
