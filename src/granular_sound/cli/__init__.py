"""The command line ``granular-sound`` (typer): a thin layer over the library."""
