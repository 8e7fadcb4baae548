"""Placement error over simulated charge cycles (issue: arm kinematics and the placing loop).

Runs N full ship cycles in-process on ``config/sim.toml`` — the real localiser on rendered
frames, IK planning, the re-localised correction before the last stretch of PLACE, the ship
heaving and rolling — and reads from the journal, per cycle: where the world says the plug tip
ended up against the true seat (placement error), what the arm's own joint readings say
(arm error), the vision error against the simulated truth, and the size of the correction.
Prints median / p95 / max against the alignment device's tolerance (±5 mm, ≤ 5°, paper 000).

By default the arm and the platform are in-process mocks (fast, continuous joints); with
``--drivers`` every device runs through its real driver on its emulator (Dynamixel ticks of
0.088°, ~11 s a cycle).

    python bench/placement.py [--cycles 100] [--drivers] [--heave-mm 2]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

from rigd import config as cfgmod
from rigd.daemon import Daemon
from rigd.mocks.sim import with_mock_devices
from rigd.server import Peer

ME = Peer(os.getpid(), os.getuid(), os.getgid())


def bench_config(tmp: Path, drivers: bool, heave_m: float, seed: int) -> cfgmod.Config:
    data = tomllib.loads(cfgmod.embedded_path("sim.toml").read_text())
    data["daemon"].update(socket_path=str(tmp / "rigd.sock"), state_dir=str(tmp),
                          log_level="error")
    data["sim"].update(charge_time_s=0.2, seed=seed)
    data["sim"]["motion"]["heave"] = {"amplitude_m": heave_m, "period_s": 8.0}
    data["plan"].update(velocity_scale=1.0, acceleration_scale=1.0)
    if not drivers:
        data = with_mock_devices(data)
    return cfgmod.parse(data, str(cfgmod.embedded_path("sim.toml")))


async def run(n: int, drivers: bool, heave_m: float) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="rigd-place-") as tmpd:
        d = Daemon(bench_config(Path(tmpd), drivers, heave_m, seed=11))
        ready = asyncio.Event()
        task = asyncio.create_task(d.run(ready))
        await asyncio.wait_for(ready.wait(), 60)
        assert d.cycle is not None
        try:
            for i in range(n):
                t0 = time.monotonic()
                if d.safety.latch is not None:
                    await d.handle("reset", {}, ME)
                    if d.cycle.held:
                        await d.handle("abort", {}, ME)
                while d.cycle.running or d.cycle.state != "IDLE":
                    await asyncio.sleep(0.02)
                await d.handle("start", {}, ME)
                while (d.cycle.running or d.cycle.state != "IDLE") and d.safety.latch is None:
                    if task.done():  # the daemon took a SIGTERM/SIGINT: stop here
                        raise SystemExit("the daemon stopped")
                    await asyncio.sleep(0.02)
                await asyncio.sleep(0.05)
                h = (await d.handle("history", {"limit": 1}, ME))["cycles"][0]
                h["wall_s"] = time.monotonic() - t0
                out.append(h)
                print(f"  cycle {i + 1:3d}/{n}: {h['outcome']:<9} "
                      f"placement {h.get('placement_error_mm', float('nan')):6.3f} mm "
                      f"{h.get('placement_error_deg', float('nan')):6.3f}°", file=sys.stderr)
        finally:
            d.request_stop("bench done")
            await task
    return out


def pct(xs: list[float], p: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, round(p / 100 * (len(s) - 1))))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--cycles", type=int, default=100)
    ap.add_argument("--drivers", action="store_true", help="real drivers on their emulators")
    ap.add_argument("--heave-mm", type=float, default=2.0, help="ship heave amplitude (mm)")
    args = ap.parse_args()
    t0 = time.monotonic()
    hist = asyncio.run(run(args.cycles, args.drivers, args.heave_mm / 1e3))
    wall = time.monotonic() - t0
    done = [h for h in hist if h["outcome"] == "completed"]
    kind = "real drivers on emulators" if args.drivers else "mock arm"
    print(f"placement over {len(hist)} simulated cycles ({kind}, heave ±{args.heave_mm:g} mm, "
          f"roll ±0.03°), {wall:.0f} s")
    print(f"completed {len(done)}/{len(hist)}; outcomes: "
          + ", ".join(f"{o} {sum(1 for h in hist if h['outcome'] == o)}"
                      for o in sorted({h['outcome'] for h in hist})))
    print(f"{'measure':<40} {'median':>8} {'p95':>8} {'max':>8}")
    rows = [("placement error vs true seat (mm)", "placement_error_mm"),
            ("placement error vs true seat (deg)", "placement_error_deg"),
            ("arm error from joint readings (mm)", "arm_error_mm"),
            ("arm error from joint readings (deg)", "arm_error_deg"),
            ("vision error vs truth (mm)", "vision_error_mm"),
            ("vision error vs truth (deg)", "vision_error_deg"),
            ("correction before the last stretch (mm)", "correction_mm")]
    for label, key in rows:
        xs = [float(h[key]) for h in hist if key in h]
        if xs:
            print(f"{label:<40} {statistics.median(xs):8.3f} {pct(xs, 95):8.3f} {max(xs):8.3f}")
    durs = [sum(h["durations_s"].values()) for h in done]
    if durs:
        print(f"{'cycle time (s)':<40} {statistics.median(durs):8.2f} {pct(durs, 95):8.2f} "
              f"{max(durs):8.2f}")
    print("tolerance of the alignment device (paper 000): ±5 mm, ≤ 5°")
    return 0


if __name__ == "__main__":
    sys.exit(main())
