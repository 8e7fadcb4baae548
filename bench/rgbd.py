"""Benchmark of the RGB-D port pose (paper 001, Algorithms 2–3): WPCA against PCA.

Renders ``--scenes`` synthetic RGB-D views of the UGV's docking port (mocks/rgbd.py: a
120 mm recessed inlet on a box body; D435-like 640×480 colour with aligned depth, σ_z =
0.0025·z², holes and flying pixels at depth edges; camera 0.4–1.2 m from the inlet, within
35° of its normal, roll ±10°), runs the classical port detector on the colour image, then
Algorithms 2–3 on its box with weighted PCA and with plain PCA (the same crop and DBSCAN
cluster), and prints

* position error (mm) of Algorithm 2's point against the centre of the inlet floor,
* orientation error (degrees) as paper 001's Eq. (10), with the round port's in-plane axis
  fixed by the image's +u (DESIGN.md's convention for symmetric targets), and the error of
  the normal alone,
* the median time of each stage (ms; wall clock on this machine, read medians only).

Paper 001 reports 6.22° (WPCA) and 7.87° (PCA) on real D435i data.

    python bench/rgbd.py --scenes 200 --seed 1
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from rigd.errors import LocaliseError
from rigd.mocks.rgbd import random_port_view
from rigd.vision.rgbd import (
    PortDetector,
    RgbdSettings,
    closest_point_in_depth,
    estimate_orientation,
    rotation_error_deg,
)


def _stats(xs: list[float]) -> str:
    if not xs:
        return f"{'-':>7} {'-':>7} {'-':>7} {'-':>7}"
    a = np.asarray(xs)
    return (f"{a.mean():7.2f} {np.median(a):7.2f} {np.percentile(a, 95):7.2f} "
            f"{a.max():7.2f}")


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table; returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--crop", choices=("window", "paper"), default="window",
                    help="depth crop: |z − z̄| ≤ τ (window) or z̄ ≤ z ≤ z̄ + τ (paper)")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    det = PortDetector()
    settings = RgbdSettings(crop=args.crop)
    pos: list[float] = []
    rot: dict[str, list[float]] = {"wpca": [], "pca": []}
    nrm: dict[str, list[float]] = {"wpca": [], "pca": []}
    times: dict[str, list[float]] = {k: [] for k in ("render", "detect", "alg2", "crop",
                                                     "dbscan", "wpca", "pca")}
    misses = 0
    failures: dict[str, int] = {"wpca": 0, "pca": 0}
    for _ in range(args.scenes):
        t0 = time.perf_counter()
        view = random_port_view(rng)
        t1 = time.perf_counter()
        dets = det.detect(view.color)
        t2 = time.perf_counter()
        times["render"].append((t1 - t0) * 1e3)
        times["detect"].append((t2 - t1) * 1e3)
        if not dets:
            misses += 1
            continue
        try:
            t3 = time.perf_counter()
            cp = closest_point_in_depth(view.depth_m, view.intrinsics, dets[0].box,
                                        settings.min_points)
            times["alg2"].append((time.perf_counter() - t3) * 1e3)
        except LocaliseError:
            failures["wpca"] += 1
            failures["pca"] += 1
            continue
        pos.append(float(np.linalg.norm(cp.point_m - view.truth.position_m)) * 1e3)
        for m in ("wpca", "pca"):
            tm: dict[str, float] = {}
            try:
                o = estimate_orientation(cp, settings, method=m, timings=tm)
            except LocaliseError:
                failures[m] += 1
                continue
            rot[m].append(rotation_error_deg(view.truth.R_canonical, o.R))
            c = float(np.clip(o.R[:, 2] @ view.truth.normal, -1.0, 1.0))
            nrm[m].append(math.degrees(math.acos(c)))
            times[m].append(tm["pca"])
            if m == "wpca":
                times["crop"].append(tm["crop"])
                times["dbscan"].append(tm["dbscan"])
    n = args.scenes
    print(f"RGB-D port pose, {n} synthetic scenes (seed {args.seed}, crop {args.crop}); "
          f"detector missed {misses}")
    print(f"{'':26s} {'mean':>7} {'median':>7} {'p95':>7} {'max':>7}   failed")
    print(f"{'position (mm), Alg. 2':26s} {_stats(pos)}   {failures['wpca']}")
    for m, paper in (("wpca", 6.22), ("pca", 7.87)):
        print(f"{m.upper() + ' Eq.10 (deg)':26s} {_stats(rot[m])}   {failures[m]}"
              f"   (paper 001: {paper:.2f})")
    for m in ("wpca", "pca"):
        print(f"{m.upper() + ' normal (deg)':26s} {_stats(nrm[m])}")
    if rot["wpca"] and rot["pca"]:
        better = np.mean(np.asarray(rot["wpca"]) <= np.asarray(rot["pca"])) \
            if len(rot["wpca"]) == len(rot["pca"]) else float("nan")
        print(f"WPCA at least as good as PCA in {100 * better:.0f} % of scenes")
    print("median ms per stage: " + ", ".join(
        f"{k} {np.median(v):.1f}" for k, v in times.items() if v))
    return 0


if __name__ == "__main__":
    sys.exit(main())
