"""Charge cycles on a moving ship (issue 15): a sweep of sea states, N cycles each.

Each row is a ``[sim.motion]`` table (docs/DESIGN.md "Ship motion"): heave 0–100 mm at periods
5–12 s, roll and pitch 0–2°, surge and sway, combined irregular seas (seeded random phases),
a loading drift. Every row runs ``--cycles`` full ship cycles on ``config/sim.toml`` in-process
(the real localiser on rendered frames, IK planning; the arm and platform in-process mocks, or
with ``--drivers`` every device through its real driver on its emulator; ``--light``: frames
with truth only and the truth localiser, for quick runs), through the one harness of the cycle
benches (bench/harness.py: every cycle bounded, a FAULT counted and reset without moving
anything, SIGINT/SIGTERM end the bench at once).

Prints, per row: cycles completed, refused by the daemon (an operating envelope), safely ended
(aborted, home), FAULT (and hung); the placement error at the instant of release from the
world's truth (median / p95 / max, mm and deg) and how many releases landed in the seat; the
ratio of the p95 to the still-water row of the same run; and a second table of the median
time per phase.

    python bench/ship_motion.py [--cycles 3] [--rows still,moderate,...] [--drivers] [--light]
    python bench/ship_motion.py --list
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

# a sibling module of this folder (``python bench/ship_motion.py`` puts bench/ on sys.path)
from harness import (
    LATCHED,
    PHASES,
    CycleResult,
    CycleRunner,
    add_arguments,
    outcomes,
    phase_medians,
    placement,
    reasons,
    run_bench,
    sim_config,
    spread,
)

from rigd import config as cfgmod


def _lin(amplitude_m: float, period_s: float) -> dict[str, float]:
    return {"amplitude_m": amplitude_m, "period_s": period_s}


def _ang(amplitude_deg: float, period_s: float) -> dict[str, float]:
    return {"amplitude_rad": math.radians(amplitude_deg), "period_s": period_s}


#: The sweep: row name → ``[sim.motion]``. The first row is the baseline of the ratios.
ROWS: dict[str, dict[str, Any]] = {
    "still": {},
    "heave-10mm-8s": {"heave": _lin(0.010, 8.0)},
    "heave-50mm-5s": {"heave": _lin(0.050, 5.0)},
    "heave-50mm-10s": {"heave": _lin(0.050, 10.0)},
    "heave-100mm-12s": {"heave": _lin(0.100, 12.0)},
    "roll-1deg-10s": {"roll": _ang(1.0, 10.0)},
    "roll-2deg-10s": {"roll": _ang(2.0, 10.0)},
    "pitch-1deg-6s": {"pitch": _ang(1.0, 6.0)},
    "pitch-2deg-6s": {"pitch": _ang(2.0, 6.0)},
    "surge-sway-30mm": {"surge": _lin(0.030, 12.0), "sway": _lin(0.030, 9.0)},
    "calm": {"sea": "calm"},
    # the issue's target: heave ±50 mm at 6–10 s with roll and pitch ±1°
    "moderate": {"sea": "moderate"},
    # the ends of the issue's 6–10 s band, with the same roll and pitch
    "moderate-6s": {"heave": _lin(0.050, 6.0), "roll": _ang(1.0, 10.0),
                    "pitch": _ang(1.0, 6.0), "random_phases": True},
    "moderate-10s": {"heave": _lin(0.050, 10.0), "roll": _ang(1.0, 10.0),
                     "pitch": _ang(1.0, 6.0), "random_phases": True},
    "irregular": {"heave": [_lin(0.030, 6.0), _lin(0.020, 9.0), _lin(0.010, 5.0)],
                  "sway": [_lin(0.015, 11.0), _lin(0.005, 7.0)],
                  "surge": _lin(0.010, 13.0),
                  "roll": [_ang(0.6, 10.0), _ang(0.3, 7.0)], "pitch": _ang(0.5, 6.5),
                  "yaw": _ang(0.2, 15.0), "random_phases": True},
    "loading-drift": {"sea": "calm", "drift_m_s": [0.0, 0.0, -0.001]},
    "rough": {"sea": "rough"},
}


def row_table(name: str, results: list[CycleResult], base_p95: float | None) -> str:
    """One line of the main table."""
    n = len(results)
    c = outcomes(results)
    mm, deg = placement(results)
    seated = sum(1 for r in results if r.placed is not None and r.placed.seated)
    released = sum(1 for r in results if r.placed is not None)
    s_mm, s_deg = spread(mm), spread(deg)
    fmm = "       -        -        -" if s_mm is None else \
        "{:8.2f} {:8.2f} {:8.2f}".format(*s_mm)
    fdeg = "     -      -      -" if s_deg is None else "{:6.2f} {:6.2f} {:6.2f}".format(*s_deg)
    ratio = "     -" if s_mm is None or not base_p95 else f"{s_mm[1] / base_p95:6.1f}"
    safe = n - c["completed"] - c["refused"] - sum(c[k] for k in LATCHED)
    return (f"{name:<17} {n:>3} {c['completed']:>4} {c['refused']:>4} {safe:>4} "
            f"{c['fault'] + c['estopped']:>5} {c['hung']:>4} {seated:>3}/{released:<3} "
            f"{fmm} {fdeg} {ratio}")


HEADER = (f"{'row':<17} {'N':>3} {'ok':>4} {'ref':>4} {'safe':>4} {'FAULT':>5} {'hung':>4} "
          f"{'seated':>7} {'mm med':>8} {'p95':>8} {'max':>8} {'° med':>6} {'p95':>6} "
          f"{'max':>6} {'p95/still':>9}")


def report(done: dict[str, list[CycleResult]], args: argparse.Namespace, wall: float) -> None:
    """Print the tables for the rows run so far."""
    kind = "real drivers on emulators" if args.drivers else "mock arm"
    vision = "truth localiser" if args.light else "real localiser on rendered frames"
    print(f"ship motion: {sum(map(len, done.values()))} cycles in {len(done)} rows ({kind}, "
          f"{vision}), {wall:.0f} s")
    print("ok completed · ref refused at start · safe ended home (aborted) · FAULT latched · "
          "hung past --cycle-timeout-s · seated: releases that landed in the seat; placement "
          "error at the release instant (world truth)")
    print(HEADER)
    still = spread(placement(done.get("still", []))[0])
    base = still[1] if still is not None else None
    for name, results in done.items():
        print(row_table(name, results, base))
    print("\nmedian time per phase (s)")
    print(f"{'row':<17} " + " ".join(f"{p[:8]:>8}" for p in PHASES))
    for name, results in done.items():
        med = phase_medians(results)
        print(f"{name:<17} " + " ".join(f"{med[p]:8.2f}" if p in med else f"{'-':>8}"
                                        for p in PHASES))
    lines = [(name, reasons(results)) for name, results in done.items()]
    if any(r for _, r in lines):
        print("\nwhy cycles did not complete")
        for name, rs in lines:
            for r in rs:
                print(f"  {name}: {r}")
    print("tolerance of the alignment device (paper 000): ±5 mm, ≤ 5°")


async def sweep(args: argparse.Namespace) -> int:
    rows = list(ROWS) if args.rows == "all" else args.rows.split(",")
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise SystemExit(f"unknown rows {unknown} (rows: {', '.join(ROWS)})")
    done: dict[str, list[CycleResult]] = {}
    t0 = time.monotonic()
    try:
        for name in rows:
            def make(tmp: Path, attempt: int, motion: dict[str, Any] = ROWS[name]
                     ) -> cfgmod.Config:
                return sim_config(tmp, args, {"seed": args.seed + 97 * (attempt - 1)}, motion)

            async with CycleRunner(make, args.cycle_timeout_s, label=name,
                                    dump=args.dump) as runner:
                done[name] = runner.results
                await runner.cycles(args.cycles)
    finally:
        report({k: v for k, v in done.items() if v}, args, time.monotonic() - t0)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_arguments(ap, cycles=3)
    ap.add_argument("--rows", default="all", help="comma-separated row names (default all)")
    ap.add_argument("--list", action="store_true", help="list the rows and exit")
    args = ap.parse_args()
    if args.list:
        for name, motion in ROWS.items():
            print(f"{name:<17} {motion}")
        return 0
    return run_bench(lambda: sweep(args))


if __name__ == "__main__":
    sys.exit(main())
