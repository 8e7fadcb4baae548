"""Cycle profiles: one module each, registered here with one line.

A profile module defines one :class:`rigd.cycle.Profile` — its states and transition tables,
a handler per state, the devices it needs, a restart hint per state, its settings tables and
models, and ``prepare(config)``, the factory of its per-cycle context — and imports the engine
(:mod:`rigd.cycle`) and the shared steps (:mod:`rigd.steps`), never :mod:`rigd.config` or
another profile. ``[cycle] profile`` names one; it is imported only when a config asks for it,
so a profile's optional dependencies (the ugv profile's RGB-D vision) cost nothing elsewhere.
"""

from __future__ import annotations

import importlib
from typing import Any

from rigd.cycle import Profile
from rigd.errors import ConfigError

#: Where each profile lives, ``module:attribute``. A new profile is one line here.
PROFILES: dict[str, str] = {
    "ship": "rigd.profiles.ship:SHIP",
    "ugv": "rigd.profiles.ugv:UGV",
}

#: The profile of a config whose ``[cycle]`` names none.
DEFAULT = "ship"


def load_profile(name: str) -> Profile[Any]:
    """The profile called ``name``. Raises ConfigError for an unknown one (ImportError, from
    the profile's module, when its dependencies are missing)."""
    try:
        module, _, attr = PROFILES[name].partition(":")
    except KeyError:
        raise ConfigError(f"unknown cycle profile {name!r} (profiles: "
                          f"{', '.join(PROFILES)})") from None
    prof = getattr(importlib.import_module(module), attr)
    if not isinstance(prof, Profile):
        raise ConfigError(f"cycle profile {name!r}: {PROFILES[name]} is not a Profile")
    return prof
