"""The ``danctl`` command line: thin typer wrappers, one module per stage. Nothing imports cli."""
