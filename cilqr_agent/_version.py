"""The installed package's version (one definition, importable from every layer)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("cilqr-agent")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
