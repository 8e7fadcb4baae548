"""Start the protocol emulators a ``[sim]`` config asks for, in-process, before any device opens.

The daemon calls :func:`start_emulators` right after it builds the :class:`World`; each
emulator handle has ``async stop()``. With only ``driver = "mock"`` devices there is nothing to
start: the mocks act on the world directly.
"""

from __future__ import annotations

from typing import Any, Protocol

from rigd.mocks.world import World

from rigd.config import Config


class EmulatorHandle(Protocol):
    """A running emulator."""

    async def stop(self) -> None:
        """Stop serving and release its port."""


async def start_emulators(world: World, config: Config) -> list[Any]:
    """Start every emulator the config's devices need; returns their handles."""
    return []
