"""Ground station: scenario, planning, safety, the fusion-center loop, engines, logbook, CLI."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("mqs")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"
