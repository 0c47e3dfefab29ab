"""Release-series checks for the LeRobot internals this package still patches (the window and
frame caches); to be replaced by checks on the installed LeRobot's behaviour."""

from packaging.version import Version


def in_series(version: str, series: tuple[str, ...]) -> bool:
    """Whether `version` belongs to one of the release series ("0.6") in `series`."""
    return ".".join(map(str, Version(version).release[:2])) in series
