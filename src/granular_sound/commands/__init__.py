"""Command-line commands, one module per part of the pipeline; each has ``register(app)``."""
