"""The ``sfmap`` command line: thin typer commands over library functions."""
