"""The package version (from the installed metadata)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("granular-sound")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"
