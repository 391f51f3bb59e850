"""The names and versions that identify a run file and its checkpoint (docs/FORMATS.md)."""

RUN_FORMAT = "granular-sound run"
RUN_FORMAT_VERSION = 1
CHECKPOINT_FORMAT = "granular-sound checkpoint"
