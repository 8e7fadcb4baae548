"""The ``ugv`` cycle profile (paper 001): align the base, detect, RGB-D pose, plan, dock.

Placeholder until the profile is built: importing it works so that a ship config validates,
but a config that selects ``profile = "ugv"`` is refused with this reason.
"""

from __future__ import annotations

from rigd.settings import Settings


class UgvSettings(Settings):
    """``[ugv]``: not available yet."""


def __getattr__(name: str) -> object:
    if name == "UGV":
        raise ImportError("the ugv profile is not built yet")
    raise AttributeError(name)
