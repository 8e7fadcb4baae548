"""Benchmark of the monocular localiser against a plain OpenCV pipeline (prints a table).

Renders ``--scenes`` synthetic views (1280×720, fx = fy = 910 px, plumb_bob distortion, four
30 mm targets on a 120 × 80 mm layout; distance 0.5–1.5 m, tilt 0–40°, roll ±30°; every
weather in turn; blur σ 0.6–1.2 px, noise σ 1–4 grey levels, 30 % JPEG, clutter and
distractor circles) and runs on each image:

* rigd: :class:`rigd.vision.localiser.Pipeline` (contour detector, Zernike sub-pixel edges,
  bias-corrected centres, IPPE + LM; ``--edge-refine`` adds the fit to all edge points);
* baseline: global Otsu threshold, contours, ``cv2.fitEllipse`` centres, the same choice of
  which blobs are the targets, ``cv2.solvePnP(..., SOLVEPNP_IPPE)`` with the distortion.

Then ``--hard`` scenes per harbour-light condition (:func:`rigd.mocks.render.hard_scene`,
1.2–2.6 m, tilt ≤ 55°: ``glare`` a saturating highlight over a target's edge, ``blur`` linear
motion blur 3–8 px, ``sun`` a 3–6× illumination gradient, ``far`` 2–3 m, tilt ≤ 60°, clear
or fog), each its own row (``--hard 0`` skips them).

It prints, per weather, per condition and overall, the detection rate, the translation error
of the plate origin (median, p95, max; mm), the rotation error (median, p95, max; degrees)
and the median time of each stage (ms). A pose more than 10 mm off counts as a wrong
detection (not in the error statistics). Timing is wall-clock on this machine: read
medians, not single frames.

    python bench/localise.py --scenes 240 --hard 60 --seed 1
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from rigd.calibration.camera import SIM_CAMERA_FILE, load_camera_info
from rigd.calibration.plate import SIM_PLATE_FILE, Plate, load_plate
from rigd.devices import CameraIntrinsics
from rigd.errors import LocaliseError
from rigd.geometry import pose_distance
from rigd.mocks.render import HARD_CONDITIONS, WEATHERS, hard_scene, random_scene, render_scene
from rigd.vision.detect import Detection
from rigd.vision.localiser import Pipeline
from rigd.vision.pose import canonical_symmetry, match_targets, to_T
from rigd.vision.subpixel import undistort_px

WRONG_M = 0.010


def baseline(image: np.ndarray, intr: CameraIntrinsics, plate: Plate) -> np.ndarray:
    """Plain OpenCV: Otsu, contours, fitEllipse centres, IPPE → T_camera_plate.

    Raises LocaliseError when it finds no pose."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    _, binary = cv2.threshold(grey, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    contours, _ = cv2.findContours(binary, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    dets: list[Detection] = []
    for c in contours:
        area = cv2.contourArea(c)
        if area < 30 or len(c) < 5:
            continue
        (cu, cv_), (ew, eh), ang = cv2.fitEllipse(c)
        a, b = max(ew, eh) / 2, min(ew, eh) / 2
        if b < 0.3 * a or abs(area / (math.pi * a * b) - 1) > 0.12:
            continue
        dets.append(Detection(box=(cu - a, cv_ - a, cu + a, cv_ + a), score=area,
                              ellipse=((cu, cv_), (ew, eh), ang)))
    dets.sort(key=lambda d: -d.score)
    if len(dets) < plate.n_targets:
        raise LocaliseError(f"baseline saw {len(dets)} blobs")
    K, D = np.asarray(intr.K), np.asarray(intr.D)
    raw = np.array([d.centre for d in dets])
    m = match_targets(undistort_px(raw, K, D), [d.diameter_px for d in dets], plate, K)
    img = raw[list(m.detections)].reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(plate.points_m.reshape(-1, 1, 3), img, K, D,
                                  flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise LocaliseError("baseline IPPE failed")
    T, _ = canonical_symmetry(to_T(rvec, tvec), plate, K)
    return T


@dataclass
class Tally:
    """Results of one method on a set of scenes."""

    n: int = 0
    found: int = 0
    wrong: int = 0
    trans_m: list[float] = field(default_factory=list)
    rot_rad: list[float] = field(default_factory=list)

    def add(self, T: np.ndarray | None, G: np.ndarray) -> None:
        self.n += 1
        if T is None:
            return
        dt, dr = pose_distance(T, G)
        if dt > WRONG_M:
            self.wrong += 1
            return
        self.found += 1
        self.trans_m.append(dt)
        self.rot_rad.append(dr)

    def stats(self) -> tuple[str, str, str]:
        det = f"{100 * self.found / max(self.n, 1):5.1f}%" + (f" ({self.wrong}✗)" if self.wrong
                                                               else "")
        if not self.trans_m:
            return det, "-", "-"
        t = np.asarray(self.trans_m) * 1e3
        r = np.degrees(np.asarray(self.rot_rad))
        ts = f"{np.median(t):.3f} {np.percentile(t, 95):.3f} {t.max():.3f}"
        rs = f"{np.median(r):.3f} {np.percentile(r, 95):.3f} {r.max():.3f}"
        return det, ts, rs

    def p95(self) -> tuple[float, float]:
        if not self.trans_m:
            return math.nan, math.nan
        return (float(np.percentile(np.asarray(self.trans_m) * 1e3, 95)),
                float(np.degrees(np.percentile(self.rot_rad, 95))))


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the exit status."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=240, help="number of scenes (≥ 200 asked)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--hard", type=int, default=30,
                    help="scenes per harbour-light condition (0: none)")
    ap.add_argument("--edge-refine", action="store_true",
                    help="rigd with the optional edge refinement stage")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    intr = load_camera_info(SIM_CAMERA_FILE)
    plate = load_plate(SIM_PLATE_FILE)
    pipe = Pipeline(plate, edge_refine=args.edge_refine)
    rng = np.random.default_rng(args.seed)
    rows = (*WEATHERS, "all", *HARD_CONDITIONS, "hard")
    ours: dict[str, Tally] = {w: Tally() for w in rows}
    base: dict[str, Tally] = {w: Tally() for w in rows}
    timing: dict[str, list[float]] = {}
    hard_ms: list[float] = []
    fails: dict[str, int] = {}
    t_start = time.perf_counter()
    scenes = [(WEATHERS[i % len(WEATHERS)], "all") for i in range(args.scenes)]
    scenes += [(c, "hard") for _ in range(max(args.hard, 0)) for c in HARD_CONDITIONS]
    for row, group in scenes:
        spec = (random_scene(rng, intr, plate, weather=row) if group == "all"
                else hard_scene(rng, intr, plate, row))
        view = render_scene(intr, plate, replace(spec, fresh_noise=True))
        G = view.T_camera_plate
        T: np.ndarray | None
        try:
            res = pipe.run(view.image, intr)
            T = res.T_camera_plate
            if group == "all":
                for k, v in res.timing_ms.items():
                    timing.setdefault(k, []).append(v)
            else:
                hard_ms.append(res.timing_ms["total"])
        except LocaliseError as exc:
            T = None
            key = f"{row}: " + str(exc).split("(")[0][:60].strip()
            fails[key] = fails.get(key, 0) + 1
        t0 = time.perf_counter()
        Tb: np.ndarray | None
        try:
            Tb = baseline(view.image, intr, plate)
        except LocaliseError:
            Tb = None
        if group == "all":
            timing.setdefault("baseline", []).append((time.perf_counter() - t0) * 1e3)
        for w in (row, group):
            ours[w].add(T, G)
            base[w].add(Tb, G)
    elapsed = time.perf_counter() - t_start

    print(f"rigd localise benchmark: {args.scenes} scenes + {args.hard} per hard condition, "
          f"seed {args.seed}, 1280×720, {elapsed:.0f} s")
    print("translation of the plate origin in mm, rotation in degrees: median p95 max\n")
    hdr = f"{'weather':9} {'n':>4} | {'rigd det':>9} {'trans mm':>20} {'rot deg':>18} | " \
          f"{'base det':>9} {'trans mm':>20} {'rot deg':>18}"
    print(hdr)
    print("-" * len(hdr))
    for w in rows:
        if ours[w].n == 0:
            continue
        if w == HARD_CONDITIONS[0]:
            print("-" * len(hdr))
        o, b = ours[w].stats(), base[w].stats()
        print(f"{w:9} {ours[w].n:4d} | {o[0]:>9} {o[1]:>20} {o[2]:>18} | "
              f"{b[0]:>9} {b[1]:>20} {b[2]:>18}")
    (ot, orr), (bt, br) = ours["all"].p95(), base["all"].p95()
    print(f"\np95 ratio baseline/rigd: translation {bt / ot:.2f}×, rotation {br / orr:.2f}×")
    print(f"targets: p95 ≤ 0.4 mm ({'met' if ot <= 0.4 else 'NOT met'}: {ot:.3f}), "
          f"≤ 0.15° ({'met' if orr <= 0.15 else 'NOT met'}: {orr:.3f}), "
          f"≥ 3× baseline ({'met' if bt / ot >= 3 and br / orr >= 3 else 'NOT met'})")
    print("\nmedian time per frame (ms, one thread):")
    for k in ("coarse", "match", "fine", "pose", "total", "baseline"):
        if k in timing:
            print(f"  {k:9} {np.median(timing[k]):7.2f}")
    if "total" in timing:
        print(f"  rigd coarse+fine: {1000 / np.median(timing['total']):.0f} frames/s "
              "on one core")
    if hard_ms:
        print(f"  hard rows total {np.median(hard_ms):7.2f}")
    if ours["hard"].n:
        hard_ok = all(ours[c].found >= 0.98 * ours[c].n and ours[c].wrong == 0
                      and ours[c].p95()[0] <= 0.8 and ours[c].p95()[1] <= 0.3
                      and max(ours[c].trans_m, default=0.0) <= 0.002
                      for c in HARD_CONDITIONS if ours[c].n)
        print(f"hard rows: found ≥ 98 %, p95 ≤ 0.8 mm / 0.3°, max ≤ 2 mm, none wrong: "
              f"{'met' if hard_ok else 'NOT met'}")
    if fails:
        print("\nrigd failures:", ", ".join(f"{k.strip()} ×{v}" for k, v in fails.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
