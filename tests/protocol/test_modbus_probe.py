"""`rigd probe modbus`: scan unit ids on the emulated line and list what answers."""

from __future__ import annotations

import asyncio
import json

import pytest

from rigd.drivers.modbus import modbus_probe_main
from rigd.mocks.modbus_emu import MODEL_DRIVE, MODEL_SENSOR, start_modbus_emulator
from rigd.mocks.world import World


@pytest.mark.parametrize("transport", ["tcp", "rtu"])
async def test_probe_lists_drives_and_sensor(transport: str,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    e = await start_modbus_emulator(World(), {"transport": transport, "units": [
        {"unit_id": 1, "kind": "servo_drive", "axis": "x"},
        {"unit_id": 3, "kind": "displacement"}]})
    try:
        ep = e.endpoint
        line = (["--tcp", f"{ep['host']}:{ep['port']}"] if transport == "tcp"
                else ["--port", ep["serial_port"], "--baud", str(ep["baudrate"]), "--parity", "N"])
        # The probe runs its own event loop (asyncio.run), so it gets a thread of its own.
        rc = await asyncio.to_thread(modbus_probe_main, [*line, "--ids", "1-4", "--json"])
    finally:
        await e.stop()
    assert rc == 0
    rows = {r["unit_id"]: r for r in map(json.loads, capsys.readouterr().out.splitlines())}
    assert sorted(rows) == [1, 3]
    assert rows[1]["kind"] == "servo_drive" and rows[1]["model"] == MODEL_DRIVE
    assert rows[1]["alarm_code"] == 0
    assert rows[3]["kind"] == "displacement" and rows[3]["model"] == MODEL_SENSOR


async def test_probe_nothing_there(capsys: pytest.CaptureFixture[str]) -> None:
    e = await start_modbus_emulator(World(), {"units": [{"unit_id": 9, "kind": "displacement"}]})
    try:
        ep = e.endpoint
        rc = await asyncio.to_thread(modbus_probe_main, ["--tcp", f"{ep['host']}:{ep['port']}",
                                                         "--ids", "1-2"])
    finally:
        await e.stop()
    assert rc == 1
