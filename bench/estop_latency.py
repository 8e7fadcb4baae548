"""E-stop latency under load: time from the ``estop`` line being written to every device
having acknowledged its stop.

The daemon runs as a subprocess on ``config/sim.toml``, a little faster, in one of three modes:
in-process mock devices (the default), every device through its real driver on its emulator
with the emulators in the daemon's process (``--drivers``), or with the emulators and the
world in a ``rigd sim`` process of their own (``--drivers --sim-process``: the drivers reach
them on ptys as they would the station's hardware). 20 clients (in two
other processes) flood ``status`` while cycles run; the bench starts a cycle, waits a random
0–3 s (so the e-stop lands in many states of the cycle), writes ``estop``, and takes the
latest of the per-device acknowledgement times (``t_ack`` in the reply, CLOCK_MONOTONIC, which
the daemon and the bench share) minus the time it wrote the line. Then ``reset`` and
``abort`` bring the rig home for the next round. Prints p50/p99/max.

    python bench/estop_latency.py [--rounds 200] [--flooders 20] [--drivers [--sim-process]]

Ends by itself; SIGINT/SIGTERM end it at once (the daemon and the simulator are stopped).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from rigd import config as cfgmod
from rigd.client import RigClient
from rigd.errors import CommandError
from rigd.mocks.sim import with_mock_devices


def bench_config(tmp: Path, drivers: bool) -> Path:
    data = tomllib.loads(cfgmod.embedded_path("sim.toml").read_text())
    # the embedded sim (rendered frames, the real localiser, IK), a little faster; the devices
    # are in-process mocks, or with --drivers the real drivers on their emulators
    data["plan"].update(velocity_scale=1.0, acceleration_scale=1.0)
    data["sim"]["charge_time_s"] = 0.5
    if not drivers:
        data = with_mock_devices(data)
    data["daemon"]["log_level"] = "error"
    path = tmp / "bench.toml"
    path.write_text(cfgmod.dump_toml(data))
    return path


def start_daemon(tmp: Path, cfg: Path, children: list[subprocess.Popen[bytes]],
                 extra: list[str] | None = None) -> str:
    """Start ``rigd run`` on ``cfg`` in ``tmp`` (appended to ``children``) and wait up to 60 s
    for its socket; returns the socket path. SystemExit if the daemon does not come up."""
    sock = str(tmp / "rigd.sock")
    proc = subprocess.Popen([sys.executable, "-m", "rigd.cli", "run", "--config", str(cfg),
                             "--socket", sock, "--state-dir", str(tmp),
                             "--log-level", "error", *(extra or [])])
    children.append(proc)
    for _ in range(1200):
        if os.path.exists(sock) or proc.poll() is not None:
            break
        time.sleep(0.05)
    if not os.path.exists(sock):
        raise SystemExit(f"the daemon did not come up (exit code {proc.poll()})")
    return sock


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


async def rounds(sock: str, n: int
                 ) -> tuple[list[float], list[float], dict[str, int], dict[str, list[float]]]:
    rng = random.Random(7)
    e2e: list[float] = []
    inside: list[float] = []
    where: dict[str, int] = {}
    refused: list[str] = []
    per_device: dict[str, list[float]] = {}
    faults: list[str] = []
    reader, writer = await asyncio.open_unix_connection(sock, limit=1 << 20)
    async with RigClient(sock) as c:
        for i in range(n):
            try:
                st = await wait_state(c, {"IDLE", "FAULT"})
                if st == "FAULT":  # a device fault latched during the undo path
                    faults.append((await c.call("status"))["latched"]["reason"])
                    if (await reset(c, refused)).get("held"):
                        await c.call("abort")
                    await wait_state(c, {"IDLE"})
            except TimeoutError as exc:  # counted, not fatal: the round is skipped
                faults.append(f"no IDLE after reset: {exc}")
                continue
            try:
                await c.call("start")
            except CommandError as exc:  # counted, not fatal: a device may answer late
                faults.append(f"start refused: {exc.code}: {exc.message}")
                await asyncio.sleep(0.5)
                continue
            await asyncio.sleep(rng.uniform(0.0, 3.0))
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
            for name, t_ack in acks.items():
                per_device.setdefault(name, []).append((t_ack - t_write) * 1e3)
            inside.append(reply["result"]["stop_ms"])
            if (await reset(c, refused)).get("held"):
                await c.call("abort")
    writer.close()
    if refused or faults:
        print(f"resets refused {len(refused)} times (e.g. {refused[:1]}); faults latched or "
              f"starts refused {len(faults)} times (e.g. {faults[:1]})")
    return e2e, inside, where, per_device


async def reset(c: RigClient, refused: list[str]) -> dict[str, object]:
    """``reset`` until the devices report healthy (under the flood one may answer late)."""
    for _ in range(50):
        try:
            return await c.call("reset")
        except CommandError as exc:
            refused.append(exc.message)
            await asyncio.sleep(0.2)
    raise SystemExit(f"reset refused 50 times: {refused[-1]}")


def pct(xs: list[float], p: float) -> float:
    s = sorted(xs)
    k = min(len(s) - 1, max(0, round(p / 100 * (len(s) - 1))))
    return s[k]


def start_sim(tmp: Path, cfg: Path, children: list[subprocess.Popen[bytes]]) -> list[str]:
    """Start ``rigd sim`` on ``cfg``; the daemon's extra arguments once it serves."""
    endpoints = tmp / "sim-endpoints.json"
    proc = subprocess.Popen([sys.executable, "-m", "rigd.cli", "sim", "--config", str(cfg),
                             "--endpoints", str(endpoints)], stdout=subprocess.DEVNULL)
    children.append(proc)
    for _ in range(1200):
        if endpoints.exists() or proc.poll() is not None:
            break
        time.sleep(0.05)
    if not endpoints.exists():
        raise SystemExit(f"rigd sim did not come up (exit code {proc.poll()})")
    return ["--sim-endpoints", str(endpoints)]


def run_bench(tmp: Path, cfg: Path, args: argparse.Namespace,
              children: list[subprocess.Popen[bytes]]
              ) -> tuple[list[float], list[float], dict[str, int], dict[str, list[float]], float]:
    """Start the daemon (and the simulator), the flooders, and run the rounds."""
    extra = start_sim(tmp, cfg, children) if args.sim_process else []
    sock = start_daemon(tmp, cfg, children, extra)
    stop_at = time.monotonic() + 3600
    ctx = mp.get_context("spawn")
    per = [args.flooders // 2, args.flooders - args.flooders // 2]
    floods = [ctx.Process(target=flood, args=(sock, k, stop_at), daemon=True)
              for k in per if k]
    for p in floods:
        p.start()
    try:
        time.sleep(1.0)
        t0 = time.monotonic()
        e2e, inside, where, per_device = asyncio.run(rounds(sock, args.rounds))
        return e2e, inside, where, per_device, time.monotonic() - t0
    finally:
        for p in floods:
            p.terminate()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--rounds", type=int, default=200)
    ap.add_argument("--flooders", type=int, default=20)
    ap.add_argument("--drivers", action="store_true",
                    help="every device through its real driver on its emulator")
    ap.add_argument("--sim-process", action="store_true",
                    help="with --drivers: the emulators in a rigd sim process of their own")
    args = ap.parse_args()
    if args.sim_process and not args.drivers:
        ap.error("--sim-process needs --drivers")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(130))
    children: list[subprocess.Popen[bytes]] = []
    with tempfile.TemporaryDirectory(prefix="rigd-bench-") as tmpd:
        tmp = Path(tmpd)
        try:
            cfg = bench_config(tmp, args.drivers)
            e2e, inside, where, per_device, wall = run_bench(tmp, cfg, args, children)
        except KeyboardInterrupt:
            return 130
        finally:
            for proc in reversed(children):  # the daemon first, then the simulator
                proc.terminate()
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
    kind = ("real drivers on emulators in a rigd sim process" if args.sim_process else
            "real drivers on in-process emulators" if args.drivers else "in-process mock devices")
    print(f"e-stop latency, {kind}, {len(e2e)} of {args.rounds} rounds measured, "
          f"{args.flooders} clients flooding "
          f"status, {wall:.0f} s, {os.cpu_count()} CPUs")
    print("states hit: " + ", ".join(f"{k} {v}" for k, v in sorted(where.items())))
    print(f"{'measure':<44} {'p50':>8} {'p99':>8} {'max':>8}")
    for name, xs in [("line written -> every device acked (ms)", e2e),
                     ("estop read -> reply sent (ms)", inside)]:
        print(f"{name:<44} {statistics.median(xs):8.3f} {pct(xs, 99):8.3f} {max(xs):8.3f}")
    for name, xs in sorted(per_device.items()):
        label = f"  line written -> {name} acked (ms)"
        print(f"{label:<44} {statistics.median(xs):8.3f} {pct(xs, 99):8.3f} {max(xs):8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
