"""Benchmark of the shipped ONNX target detector against the contour detector (prints a table).

The test set is the held-back ``test`` split of the detector's data set (``tools/dataset.py``):
its scene seeds are re-derived from the data-set seed and sizes recorded in ``model.json`` next
to the model, so none of its scenes was seen in training or validation, and each scene is
rendered afresh at the camera's full 1280×720 (the data set on disk is at half size). Both
detectors run on the same images; per weather and overall it prints precision, recall and F1
at the chosen score threshold (IoU 0.5), mAP50 and mAP50-95 (COCO-style, 101 points, IoU
0.50:0.05:0.95). The contour detector's boxes are padded ROIs by design, so it is scored by the
tight box of its fitted ellipse (fairer to it); its score is its contrast score.

Then the ONNX detector's CPU latency per 1280×720 frame (letterbox + onnxruntime on two
threads + decode; median and p95), and the whole coarse + fine pipeline
(:class:`rigd.vision.localiser.Pipeline` with the ONNX detector) in frames/s on benchmark-style
scenes (``random_scene``, as ``bench/localise.py``), with its pose success rate (≤ 10 mm).

    python -m bench.detector --model calibration/models/targets_yolo.onnx

(run as a module from the repository root: it imports ``tools.dataset``.)
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from rigd.calibration.camera import SIM_CAMERA_FILE, load_camera_info
from rigd.calibration.plate import SIM_PLATE_FILE, load_plate
from rigd.errors import LocaliseError
from rigd.mocks.render import WEATHERS, random_scene, render_scene
from rigd.vision.detect import ContourDetector, Detection, Detector, OnnxDetector
from rigd.vision.localiser import Pipeline
from tools.dataset import evaluate_detections, render_sample, split_seeds

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "calibration" / "models" / \
    "targets_yolo.onnx"
WRONG_M = 0.010


def ellipse_box(d: Detection) -> tuple[float, float, float, float]:
    """Tight axis-aligned box of a detection's ellipse (its box if it has none)."""
    if d.ellipse is None:
        return d.box
    (cu, cv_), (ew, eh), ang = d.ellipse
    t = math.radians(ang)
    hx = math.hypot(ew / 2 * math.cos(t), eh / 2 * math.sin(t))
    hy = math.hypot(ew / 2 * math.sin(t), eh / 2 * math.cos(t))
    return (cu - hx, cv_ - hy, cu + hx, cv_ + hy)


def run_detector(det: Detector, image: np.ndarray, tight: bool) -> tuple[np.ndarray, np.ndarray]:
    """(boxes K×4, scores K) of one image."""
    ds = det.detect(image)
    boxes = np.array([ellipse_box(d) if tight else d.box for d in ds], np.float64).reshape(-1, 4)
    return boxes, np.array([d.score for d in ds], np.float64)


def fmt(m: dict[str, float]) -> str:
    """P R F1 mAP50 mAP50-95 as a table cell."""
    return (f"{m['precision']:6.3f} {m['recall']:6.3f} {m['f1']:6.3f} {m['map50']:6.3f} "
            f"{m['map50_95']:6.3f}")


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the exit status."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--conf", type=float, default=0.25, help="the chosen score threshold")
    ap.add_argument("--scenes", type=int, default=0, help="limit the test scenes (0: all)")
    ap.add_argument("--latency-frames", type=int, default=100)
    ap.add_argument("--pipeline-frames", type=int, default=60)
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    ap.add_argument("--seed", type=int, default=1, help="seed of the pipeline scenes")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    info = json.loads((args.model.parent / "model.json").read_text())
    ds = info["dataset"]
    sizes = ds["sizes"]
    seeds = split_seeds(int(ds["seed"]), sizes["train"], sizes["val"], sizes["test"])["test"]
    if args.scenes:
        seeds = seeds[: args.scenes]
    intr = load_camera_info(SIM_CAMERA_FILE)
    plate = load_plate(SIM_PLATE_FILE)
    onnx_det = OnnxDetector(args.model, conf=0.001, iou=0.7, threads=args.threads)
    contour = ContourDetector()
    keys = (*WEATHERS, "all")
    res: dict[str, dict[str, tuple[list[tuple[np.ndarray, np.ndarray]], list[np.ndarray]]]] = {
        name: {k: ([], []) for k in keys} for name in ("onnx", "contour")}
    n_weather = dict.fromkeys(keys, 0)
    t0 = time.perf_counter()
    for s in seeds:
        smp = render_sample(s, intr, plate)
        for k in (smp.spec.weather, "all"):
            n_weather[k] += 1
        for name, det, tight in (("onnx", onnx_det, False), ("contour", contour, True)):
            pred = run_detector(det, smp.image, tight)
            for k in (smp.spec.weather, "all"):
                res[name][k][0].append(pred)
                res[name][k][1].append(smp.boxes_px)
    eval_s = time.perf_counter() - t0

    size_kb = args.model.stat().st_size / 1024
    h, w = onnx_det.input_shape
    print(f"rigd detector benchmark: {len(seeds)} held-back test scenes (data-set seed "
          f"{ds['seed']}), 1280×720, {eval_s:.0f} s")
    print(f"model {args.model.name}: {size_kb:.0f} KiB, input {h}×{w}, threshold {args.conf}; "
          "P/R/F1 at IoU 0.5\n")
    hdr = (f"{'weather':9} {'imgs':>4} {'tgts':>5} | {'onnx P':>6} {'R':>6} {'F1':>6} "
           f"{'mAP50':>6} {'50-95':>6} | {'cont P':>6} {'R':>6} {'F1':>6} {'mAP50':>6} "
           f"{'50-95':>6}")
    print(hdr)
    print("-" * len(hdr))
    summary: dict[str, dict[str, dict[str, float]]] = {}
    for k in keys:
        if n_weather[k] == 0:
            continue
        mo = evaluate_detections(*res["onnx"][k], conf=args.conf)
        mc = evaluate_detections(*res["contour"][k], conf=0.0)
        summary[k] = {"onnx": mo, "contour": mc}
        print(f"{k:9} {n_weather[k]:4d} {int(mo['n_gt']):5d} | {fmt(mo)} | {fmt(mc)}")

    # latency of the ONNX detector on full frames, two threads
    lat_det = OnnxDetector(args.model, conf=args.conf, iou=0.7, threads=args.threads)
    rng = np.random.default_rng(args.seed)
    frames = []
    for i in range(max(args.latency_frames, args.pipeline_frames)):
        spec = random_scene(rng, intr, plate, weather=WEATHERS[i % len(WEATHERS)])
        frames.append(render_scene(intr, plate, replace(spec, fresh_noise=True)))
    for v in frames[:5]:
        lat_det.detect(v.image)  # warm-up
    lat = []
    for v in frames[: args.latency_frames]:
        t = time.perf_counter()
        lat_det.detect(v.image)
        lat.append((time.perf_counter() - t) * 1e3)
    print(f"\nONNX detector latency per 1280×720 frame (letterbox + onnxruntime {args.threads} "
          f"threads + decode), {len(lat)} frames: median {np.median(lat):.2f} ms, "
          f"p95 {np.percentile(lat, 95):.2f} ms")

    pipe = Pipeline(plate, lat_det)
    totals, coarse, ok = [], [], 0
    for v in frames[: args.pipeline_frames]:
        t = time.perf_counter()
        try:
            r = pipe.run(v.image, intr)
            dt = float(np.linalg.norm(r.T_camera_plate[:3, 3] - v.T_camera_plate[:3, 3]))
            ok += int(dt <= WRONG_M)
            coarse.append(r.timing_ms.get("coarse", math.nan))
        except LocaliseError:
            pass
        totals.append((time.perf_counter() - t) * 1e3)
    med = float(np.median(totals))
    print(f"coarse (ONNX) + fine pipeline at 1280×720, {len(totals)} benchmark scenes: median "
          f"{med:.2f} ms/frame (p95 {np.percentile(totals, 95):.2f}) = {1000 / med:.1f} "
          f"frames/s; coarse stage median {np.nanmedian(coarse):.2f} ms; pose within 10 mm "
          f"on {ok}/{len(totals)}")
    print(f"(target ≥ 30 frames/s: {'met' if 1000 / med >= 30 else 'NOT met'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
