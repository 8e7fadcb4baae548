"""E-stop latency under load: time from the ``estop`` line being written to every device
having acknowledged its stop.

The daemon runs as a subprocess on a fast copy of ``config/sim.toml``; 20 clients (in two
other processes) flood ``status`` while cycles run; the bench starts a cycle, waits a random
0–0.6 s (so the e-stop lands in every state of the cycle), writes ``estop``, and takes the
latest of the per-device acknowledgement times (``t_ack`` in the reply, CLOCK_MONOTONIC, which
the daemon and the bench share) minus the time it wrote the line. Then ``reset`` and
``abort`` bring the rig home for the next round. Prints p50/p99/max.

    python bench/estop_latency.py [--rounds 200] [--flooders 20]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from rigd import config as cfgmod
from rigd.client import RigClient


def bench_config(tmp: Path) -> Path:
    data = tomllib.loads(cfgmod.embedded_path("sim.toml").read_text())
    data["plan"].update(velocity_scale=1.0, acceleration_scale=1.0)
    data["arm"]["max_velocity_rad_s"] = [6.0] * 6
    data["cycle"]["steady_window_s"] = 0.1
    data["sim"]["charge_time_s"] = 0.5
    data["platform"]["drive_speed_m_s"] = 1.0
    data["servo_drives"]["feed"]["max_speed_m_s"] = 1.0
    data["platform"]["axis_speed_m_s"] = 0.3
    data["linear_axis"]["max_speed_m_s"] = 0.3
    path = tmp / "bench.toml"
    path.write_text(cfgmod.dump_toml(data))
    return path


def flood(sock: str, clients: int, stop_at: float) -> None:
    """Run ``clients`` connections sending ``status`` back to back until ``stop_at``."""

    async def one() -> int:
        n = 0
        async with RigClient(sock) as c:
            while time.monotonic() < stop_at:
                await c.request("status")
                n += 1
        return n

    async def main() -> None:
        await asyncio.gather(*(one() for _ in range(clients)), return_exceptions=True)

    asyncio.run(main())


async def wait_state(c: RigClient, states: set[str], timeout: float = 20.0) -> str:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        st = (await c.call("status"))["state"]
        if st in states:
            return st
        await asyncio.sleep(0.01)
    raise TimeoutError(f"state not in {states}")


async def rounds(sock: str, n: int) -> tuple[list[float], list[float], dict[str, int]]:
    rng = random.Random(7)
    e2e: list[float] = []
    inside: list[float] = []
    where: dict[str, int] = {}
    reader, writer = await asyncio.open_unix_connection(sock, limit=1 << 20)
    async with RigClient(sock) as c:
        for i in range(n):
            await wait_state(c, {"IDLE"})
            await c.call("start")
            await asyncio.sleep(rng.uniform(0.0, 0.6))
            st = (await c.call("status"))["state"]
            where[st] = where.get(st, 0) + 1
            line = json.dumps({"id": i, "cmd": "estop"}).encode() + b"\n"
            t_write = time.monotonic()
            writer.write(line)
            await writer.drain()
            reply = json.loads(await reader.readline())
            assert reply["ok"], reply
            acks = reply["result"]["t_ack"]
            e2e.append((max(acks.values()) - t_write) * 1e3)
            inside.append(reply["result"]["stop_ms"])
            await c.call("reset")
            await c.call("abort")
    writer.close()
    return e2e, inside, where


def pct(xs: list[float], p: float) -> float:
    s = sorted(xs)
    k = min(len(s) - 1, max(0, round(p / 100 * (len(s) - 1))))
    return s[k]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--rounds", type=int, default=200)
    ap.add_argument("--flooders", type=int, default=20)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="rigd-bench-") as tmpd:
        tmp = Path(tmpd)
        cfg = bench_config(tmp)
        sock = str(tmp / "rigd.sock")
        proc = subprocess.Popen([sys.executable, "-m", "rigd.cli", "run", "--config", str(cfg),
                                 "--socket", sock, "--state-dir", str(tmp),
                                 "--log-level", "error"])
        try:
            for _ in range(200):
                if os.path.exists(sock):
                    break
                time.sleep(0.05)
            stop_at = time.monotonic() + 3600
            ctx = mp.get_context("spawn")
            per = [args.flooders // 2, args.flooders - args.flooders // 2]
            floods = [ctx.Process(target=flood, args=(sock, k, stop_at), daemon=True)
                      for k in per if k]
            for p in floods:
                p.start()
            time.sleep(1.0)
            t0 = time.monotonic()
            e2e, inside, where = asyncio.run(rounds(sock, args.rounds))
            wall = time.monotonic() - t0
            for p in floods:
                p.terminate()
        finally:
            proc.terminate()
            proc.wait(10)
    print(f"e-stop latency, {args.rounds} rounds, {args.flooders} clients flooding status, "
          f"{wall:.0f} s, {os.cpu_count()} CPUs")
    print("states hit: " + ", ".join(f"{k} {v}" for k, v in sorted(where.items())))
    print(f"{'measure':<44} {'p50':>8} {'p99':>8} {'max':>8}")
    for name, xs in [("line written -> every device acked (ms)", e2e),
                     ("estop read -> every device acked (ms)", inside)]:
        print(f"{name:<44} {statistics.median(xs):8.3f} {pct(xs, 99):8.3f} {max(xs):8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
