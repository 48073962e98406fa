"""The command line: a thin layer of click commands over importable library functions."""
