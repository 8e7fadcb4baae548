"""Placement error over simulated charge cycles (issue: arm kinematics and the placing loop).

Runs N full ship cycles in-process on ``config/sim.toml`` — the real localiser on rendered
frames, IK planning, the re-localised correction before the last stretch of PLACE, the ship
heaving ``--heave-mm`` at 8 s and rolling ±0.03° — through the one harness of the cycle benches
(bench/harness.py: every cycle bounded, a FAULT counted and reset without moving anything,
SIGINT/SIGTERM end the bench at once). Per cycle: where the world says the plug tip was
against the true seat at the instant of release (placement error), what the arm's own joint
readings say (arm error), the vision error against the simulated truth, and the size of the
correction. Prints median / p95 / max against the alignment device's tolerance (±5 mm, ≤ 5°,
paper 000), and how the cycles ended.

By default the arm and the platform are in-process mocks (fast, continuous joints); with
``--drivers`` every device runs through its real driver on its emulator (Dynamixel ticks of
0.088°, ~11 s a cycle).

    python bench/placement.py [--cycles 100] [--drivers] [--heave-mm 2] [--light]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

# a sibling module of this folder (``python bench/placement.py`` puts bench/ on sys.path)
from harness import (
    CycleResult,
    CycleRunner,
    add_arguments,
    outcomes,
    placement,
    reasons,
    run_bench,
    sim_config,
    spread,
)

from rigd import config as cfgmod


def report(results: list[CycleResult], args: argparse.Namespace, wall: float,
           restarts: list[str]) -> None:
    """Print the figures of the cycles run."""
    done = [r for r in results if r.outcome == "completed"]
    kind = "real drivers on emulators" if args.drivers else "mock arm"
    print(f"placement over {len(results)} simulated cycles ({kind}, heave ±{args.heave_mm:g} mm, "
          f"roll ±0.03°), {wall:.0f} s")
    print(f"completed {len(done)}/{len(results)}; outcomes: "
          + ", ".join(f"{o} {n}" for o, n in sorted(outcomes(results).items())))
    seated = sum(1 for r in results if r.placed is not None and r.placed.seated)
    print(f"releases that landed in the seat: {seated}/"
          f"{sum(1 for r in results if r.placed is not None)}")
    print(f"{'measure':<44} {'median':>8} {'p95':>8} {'max':>8}")
    mm, deg = placement(results)
    rows = [("placement error at release, true seat (mm)", mm),
            ("placement error at release, true seat (deg)", deg)]
    for label, key in (("placement error end of PLACE (journal, mm)", "placement_error_mm"),
                       ("arm error from joint readings (mm)", "arm_error_mm"),
                       ("arm error from joint readings (deg)", "arm_error_deg"),
                       ("vision error vs truth (mm)", "vision_error_mm"),
                       ("vision error vs truth (deg)", "vision_error_deg"),
                       ("correction before the last stretch (mm)", "correction_mm")):
        rows.append((label, [float(r.history[key]) for r in results if key in r.history]))
    rows.append(("cycle time, completed (s)",
                 [sum(r.history["durations_s"].values()) for r in done]))
    for label, xs in rows:
        s = spread(xs)
        if s is not None:
            print(f"{label:<44} {s[0]:8.3f} {s[1]:8.3f} {s[2]:8.3f}")
    for line in reasons(results):
        print(f"  not completed: {line}")
    if restarts:
        print(f"daemons ended and restarted fresh: {len(restarts)} ({restarts[0]}, …)")
    print("tolerance of the alignment device (paper 000): ±5 mm, ≤ 5°")


async def run(args: argparse.Namespace) -> int:
    motion = {"heave": {"amplitude_m": args.heave_mm / 1e3, "period_s": 8.0},
              "roll": {"amplitude_rad": 0.0005, "period_s": 11.0}}

    def make(tmp: Path, attempt: int) -> cfgmod.Config:
        return sim_config(tmp, args, {"seed": args.seed + 97 * (attempt - 1)}, motion)

    t0 = time.monotonic()
    runner = CycleRunner(make, args.cycle_timeout_s, label="placement", dump=args.dump)
    try:
        async with runner:
            await runner.cycles(args.cycles)
    finally:
        report(runner.results, args, time.monotonic() - t0, runner.restarts)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_arguments(ap, cycles=100)
    ap.add_argument("--heave-mm", type=float, default=2.0, help="ship heave amplitude (mm)")
    args = ap.parse_args()
    return run_bench(lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
