"""Dynamixel bus benchmark: the driver's control tick against a naive register-by-register loop.

Six XM430-W350 servos on the pty emulator, paced as a 1 Mbps bus (10 bits per byte, Return
Delay Time 0). The emulator runs in a child process so that it does not share the driver's GIL.

- ``driver``: DynamixelArm on the shared bus thread, ticks back to back (tick_hz=1000), a new
  goal for every joint each tick: one GroupSyncRead of the 18-byte indirect block + one
  GroupSyncWrite of the goal block per tick.
- ``naive``: per tick, READ of present position, velocity, current, hardware error status and
  moving for each servo (5 × 6 instruction/status pairs) and one WRITE of each goal position.

Run: ``/work/venv/bin/python bench/dynamixel_bus.py [--seconds 3]``. Prints a table.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import statistics
import time
from multiprocessing.connection import Connection
from typing import Any

import dynamixel_sdk as sdk

from rigd.drivers import dynamixel as dxl
from rigd.drivers import dynamixel_tables as T
from rigd.mocks.dynamixel_emu import DynamixelEmulator, EmulatedServo

N = 6
BAUD = 1_000_000


def _emulator_child(conn: Connection) -> None:
    servos = [EmulatedServo(i, T.XM430_W350, None, time.monotonic) for i in range(1, N + 1)]
    for s in servos:
        s.mem[9] = 0  # Return Delay Time 0, as commissioned for a fast bus
    emu = DynamixelEmulator(servos, wire_baud=BAUD).start()
    conn.send(emu.port_path)
    while True:
        msg = conn.recv()
        if msg == "counters":
            c = emu.counters
            conn.send((c.rx_bytes, c.tx_bytes))
        elif msg == "stop":
            emu.stop()
            return


class Child:
    """The emulator in its own process."""

    def __init__(self) -> None:
        ctx = mp.get_context("fork")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_emulator_child, args=(child,), daemon=True)
        self.proc.start()
        self.port: str = self.conn.recv()

    def counters(self) -> tuple[int, int]:
        self.conn.send("counters")
        rx, tx = self.conn.recv()
        return int(rx), int(tx)

    def stop(self) -> None:
        self.conn.send("stop")
        self.proc.join(timeout=5)


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


async def bench_driver(seconds: float) -> dict[str, Any]:
    child = Child()
    try:
        s = dxl.DynamixelArmSettings(
            driver="dynamixel", port=child.port, joints=tuple(f"j{i}" for i in range(N)),
            ids=tuple(range(1, N + 1)), lower_rad=(-2.0,) * N, upper_rad=(2.0,) * N,
            max_velocity_rad_s=(3.0,) * N, tick_hz=1000, latency_timer_ms=16, timeout_s=2.0)
        arm = dxl.DynamixelArm("arm", s)
        await arm.open()
        bus = arm.bus
        await arm.read_joints()
        t0, ticks0 = time.perf_counter(), bus.stats.ticks
        rx0, tx0 = child.counters()
        n0 = len(bus.stats.tick_times_s)
        k = 0
        while time.perf_counter() - t0 < seconds:
            k += 1
            goal = 0.5 * (1 if k % 2 else -1)
            await arm.move_joints([goal] * N)  # returns after the tick that sent it
        dt = time.perf_counter() - t0
        ticks = bus.stats.ticks - ticks0
        rx, tx = child.counters()
        times = bus.stats.tick_times_s[n0:]
        out = {"ticks_s": ticks / dt, "bytes_tick": (rx - rx0 + tx - tx0) / ticks,
               "p50_ms": 1e3 * statistics.median(times), "p99_ms": 1e3 * _pct(times, 0.99),
               "retries": bus.stats.retries}
        await arm.close()
        return out
    finally:
        child.stop()


def bench_naive(seconds: float) -> dict[str, Any]:
    child = Child()
    try:
        port = dxl._PortHandler(child.port, 16)
        assert port.openPort() and port.setBaudRate(BAUD)
        ph = sdk.PacketHandler(2.0)
        for i in range(1, N + 1):
            ph.write1ByteTxRx(port, i, 64, 1)
        items = [(132, 4), (128, 4), (126, 2), (70, 1), (122, 1)]
        rx0, tx0 = child.counters()
        times = []
        failures = 0
        t0 = time.perf_counter()
        k = 0
        while time.perf_counter() - t0 < seconds:
            k += 1
            ts = time.perf_counter()
            for i in range(1, N + 1):
                for addr, size in items:
                    _, r, _ = ph.readTxRx(port, i, addr, size)
                    failures += r != sdk.COMM_SUCCESS
            for i in range(1, N + 1):
                r, _ = ph.write4ByteTxRx(port, i, 116, 2048 + (300 if k % 2 else -300))
                failures += r != sdk.COMM_SUCCESS
            times.append(time.perf_counter() - ts)
        dt = time.perf_counter() - t0
        rx, tx = child.counters()
        port.closePort()
        return {"ticks_s": len(times) / dt, "bytes_tick": (rx - rx0 + tx - tx0) / len(times),
                "p50_ms": 1e3 * statistics.median(times), "p99_ms": 1e3 * _pct(times, 0.99),
                "retries": failures}
    finally:
        child.stop()


def main() -> None:
    """Run both loops and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    a = ap.parse_args()
    rows = [("driver (sync read + sync write)", asyncio.run(bench_driver(a.seconds))),
            ("naive (read each register)", bench_naive(a.seconds))]
    wire = {name: r["bytes_tick"] * 10 / BAUD * 1e3 for name, r in rows}
    print(f"six XM430-W350 on the emulator, {BAUD} baud pacing, {a.seconds:.0f} s each")
    print(f"{'loop':34} {'ticks/s':>8} {'bytes/tick':>10} {'wire ms/tick':>12} "
          f"{'p50 ms':>7} {'p99 ms':>7} {'retries/fails':>13}")
    for name, r in rows:
        print(f"{name:34} {r['ticks_s']:8.1f} {r['bytes_tick']:10.0f} {wire[name]:12.2f} "
              f"{r['p50_ms']:7.2f} {r['p99_ms']:7.2f} {r['retries']:13d}")


if __name__ == "__main__":
    main()
