"""The station in a charging network: OCPP 2.0.1 to a central system (:mod:`rigd.net.ocpp`)
and MQTT telemetry (:mod:`rigd.net.mqtt`), each a :class:`rigd.services.Service`.

This package imports only rigd's core (errors, settings, journal) and the services seam; it
reaches the rig through :class:`rigd.services.Host` alone.
"""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from pathlib import Path
from typing import Any


async def first_of(*coros: Coroutine[Any, Any, Any]) -> None:
    """Run ``coros`` as tasks until the first ends; cancel the others (and wait for them);
    then raise what the first raised, if anything."""
    tasks = [asyncio.ensure_future(c) for c in coros]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    for t in done:
        t.result()


def existing_ca_file(v: str | None) -> str | None:
    """A settings validator's check of a ``ca_file`` key: None, or a file that exists."""
    if v is not None and not Path(v).is_file():
        raise ValueError(f"CA file {v} not found")
    return v
