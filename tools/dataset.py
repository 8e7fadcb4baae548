"""YOLO-format data set of the plate's circular targets, rendered by ``mocks/render.py``.

Every image is one *scene*, fully determined by its integer scene seed: the seed picks the
pose (distance 0.35–2.5 m, tilt 0–60°, any roll, the plate inside the frame, partly out of it,
or absent), the weather (all of :data:`rigd.mocks.render.WEATHERS`), blur, noise, brightness,
contrast, JPEG, clutter and distractor circles (3–16 dark, target-like ellipses), and the hard
negatives added after rendering: partial occluders (bars and polygons over the plate) and glare
(a saturating bright blob). The benchmark (``bench/localise.py``) uses 0.5–1.5 m, ≤ 40° tilt,
±30° roll and whole plates only, so this covers a wider range.

Labels come from the ground truth: each circle's outline (256 points on the plate) is projected
with the camera model, plumb_bob distortion included (:func:`rigd.mocks.render.project_points`),
and its bounding box, clipped to the image, is the label. A target less than
``MIN_VISIBLE`` visible (cut by the image border or hidden by an occluder) gets no label.

Splits are by scene seed: the seeds of train, val and test are drawn once from ``--seed``
and are disjoint, so no scene is shared across splits. Images are written at ``--scale`` of the
camera's resolution (default 0.5: 640×360, what a 384×640 letterboxed network sees of a
1280×720 frame, resized with the same INTER_LINEAR as the letterbox); labels are normalised, so
they hold at any scale. Layout (ultralytics)::

    OUT/images/{train,val,test}/s0123456789.png
    OUT/labels/{train,val,test}/s0123456789.txt   class cx cy w h (normalised)
    OUT/data.yaml, OUT/manifest.json (seeds per split, arguments)

    python tools/dataset.py --out /tmp/targets_ds --seed 2024 --train 2400 --val 240 --test 360
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from rigd.calibration.camera import SIM_CAMERA_FILE, load_camera_info
from rigd.calibration.plate import SIM_PLATE_FILE, Plate, load_plate
from rigd.devices import CameraIntrinsics
from rigd.mocks.render import (
    WEATHERS,
    SceneSpec,
    plate_outline_m,
    plate_pose,
    project_points,
    render_scene,
)

#: The one class of the data set (ultralytics ``names``).
NAMES: dict[int, str] = {0: "target"}
#: A target whose visible fraction is below this gets no label.
MIN_VISIBLE = 0.6
#: Points on each circle's outline when projecting it.
OUTLINE_POINTS = 256
SPLITS: tuple[str, ...] = ("train", "val", "test")


@dataclass(frozen=True)
class Sample:
    """One rendered scene with its labels.

    ``boxes_px``: K×4 (u0, v0, u1, v1) of the labelled targets in full-resolution pixels;
    ``centres_px``: K×2 projected circle centres of those targets; ``target_index``: which
    plate target each label is; ``visible``: visible fraction of every plate target (0 when the
    plate is absent); ``kind``: "whole", "partial" (plate cut by the border) or "absent".
    """

    image: np.ndarray
    boxes_px: np.ndarray
    centres_px: np.ndarray
    target_index: np.ndarray
    visible: np.ndarray
    spec: SceneSpec
    kind: str
    extras: dict[str, float | int | str] = field(default_factory=dict)


def circle_outlines_px(intr: CameraIntrinsics, plate: Plate, T_camera_plate: np.ndarray,
                       n: int = OUTLINE_POINTS) -> np.ndarray:
    """Projected outline of every target: (n_targets, n, 2) distorted pixel coordinates."""
    a = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    r = plate.radius_m
    out = []
    for cx, cy in plate.targets_m:
        pts = np.stack([cx + r * np.cos(a), cy + r * np.sin(a), np.zeros(n)], axis=1)
        out.append(project_points(intr, T_camera_plate, pts))
    return np.asarray(out)


def _draw_pose(rng: np.random.Generator, intr: CameraIntrinsics, plate: Plate,
               kind: str) -> np.ndarray:
    """A T_camera_plate of the given kind (whole plate in view, partly out, or absent)."""
    w, h = intr.width, intr.height
    fx = float(intr.K[0, 0])
    x0, y0, x1, y1 = plate_outline_m(plate)
    corners = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], np.float64)
    T = np.eye(4)
    for _ in range(400):
        dist = float(math.exp(rng.uniform(math.log(0.35), math.log(2.5))))
        tilt = float(math.radians(60) * math.sqrt(rng.uniform(0, 1)))
        roll = float(rng.uniform(-math.pi, math.pi))
        axis = float(rng.uniform(0, 2 * math.pi))
        if kind == "absent":
            # off to one side, beyond the image (but in front of the camera)
            side = rng.choice([-1.0, 1.0])
            off = (float(side * rng.uniform(0.9, 1.3) * w), float(rng.uniform(-0.5, 0.5) * h))
            T = plate_pose(dist, tilt, roll, axis, off, fx)
            uv = project_points(intr, T, corners)
            if uv[:, 0].min() > w + 5 or uv[:, 0].max() < -5:
                return T
            continue
        span = 0.45 if kind == "whole" else 0.7
        off = (float(rng.uniform(-span, span) * w), float(rng.uniform(-span, span) * h))
        T = plate_pose(dist, tilt, roll, axis, off, fx)
        uv = project_points(intr, T, corners)
        inside = (uv[:, 0].min() > 4 and uv[:, 1].min() > 4 and uv[:, 0].max() < w - 5
                  and uv[:, 1].max() < h - 5)
        if kind == "whole" and inside:
            return T
        if kind == "partial" and not inside:
            c = uv.mean(axis=0)
            if 0 <= c[0] < w and 0 <= c[1] < h:
                return T
    return T


def draw_scene(scene_seed: int, intr: CameraIntrinsics, plate: Plate) -> tuple[SceneSpec, str]:
    """The SceneSpec and pose kind of scene ``scene_seed`` (deterministic)."""
    rng = np.random.default_rng([scene_seed, 0x7A12])
    u = rng.random()
    kind = "absent" if u < 0.08 else ("partial" if u < 0.20 else "whole")
    T = _draw_pose(rng, intr, plate, kind)
    weather = WEATHERS[int(rng.integers(len(WEATHERS)))]
    jpeg = int(rng.integers(60, 96)) if rng.random() < 0.35 else None
    spec = SceneSpec(T_camera_plate=T, seed=int(scene_seed), weather=weather,
                     blur_px=float(rng.uniform(0.4, 2.0)),
                     noise_grey=float(rng.uniform(0.5, 6.0)),
                     brightness_grey=float(rng.uniform(-40, 40)),
                     contrast=float(rng.uniform(0.6, 1.15)), jpeg_quality=jpeg,
                     clutter=bool(rng.random() < 0.9),
                     distractors=int(rng.integers(3, 17)), supersample=4,
                     fresh_noise=False)
    return spec, kind


def _occluders(rng: np.random.Generator, image: np.ndarray, outlines: np.ndarray,
               ) -> tuple[np.ndarray, int]:
    """Paint 0–2 occluders (bars, polygons) near the plate; returns the mask and the count."""
    h, w = image.shape[:2]
    mask = np.zeros((h, w), np.uint8)
    n = int(rng.choice([0, 0, 0, 0, 0, 1, 1, 2]))
    if n == 0 or len(outlines) == 0:
        return mask, 0
    for _ in range(n):
        k = int(rng.integers(len(outlines)))
        c = outlines[k].mean(axis=0)
        rad = float(np.ptp(outlines[k][:, 0]) / 2 + 1)
        # the edge of the occluder passes near the target's centre, so it hides part of it
        ang = float(rng.uniform(0, 2 * math.pi))
        d = float(rng.uniform(-0.2, 1.4)) * rad
        p = c + d * np.array([math.cos(ang), math.sin(ang)])
        if rng.random() < 0.5:  # a bar (cable, arm, rope)
            length = float(rng.uniform(3, 12)) * rad
            thick = float(rng.uniform(0.5, 2.0)) * rad
            q = np.array([-math.sin(ang), math.cos(ang)])
            n_ = np.array([math.cos(ang), math.sin(ang)])
            poly = np.array([p - q * length + n_ * 0, p + q * length,
                             p + q * length + n_ * thick, p - q * length + n_ * thick])
        else:  # an irregular blob on the far side of the edge
            base = p + np.array([math.cos(ang), math.sin(ang)]) * rad * 1.5
            aa = np.sort(rng.uniform(0, 2 * math.pi, 7))
            rr = rng.uniform(1.0, 2.2, 7) * rad
            poly = base + np.stack([rr * np.cos(aa), rr * np.sin(aa)], axis=1)
        cv2.fillPoly(mask, [np.round(poly).astype(np.int32)], 255, cv2.LINE_AA)
    ys, xs = np.nonzero(mask)
    if len(ys) == 0:
        return mask, n
    y0, y1 = max(int(ys.min()) - 4, 0), min(int(ys.max()) + 5, h)
    x0, x1 = max(int(xs.min()) - 4, 0), min(int(xs.max()) + 5, w)
    grey = float(rng.uniform(20, 230))
    grain = rng.standard_normal((y1 - y0, x1 - x0)).astype(np.float32)
    shade = grey + np.asarray(cv2.GaussianBlur(grain, (0, 0), 3), np.float32) * 6
    alpha = cv2.GaussianBlur(mask[y0:y1, x0:x1].astype(np.float32) / 255.0, (0, 0), 0.8)
    roi = image[y0:y1, x0:x1].astype(np.float32)
    out = roi * (1 - alpha[..., None]) + shade[..., None] * alpha[..., None]
    image[y0:y1, x0:x1] = np.clip(out, 0, 255).astype(np.uint8)
    return mask, n


def _glare(rng: np.random.Generator, image: np.ndarray, outlines: np.ndarray) -> float:
    """Add a saturating bright blob (sun glint) near the plate half of the time; its peak."""
    if rng.random() >= 0.3:
        return 0.0
    h, w = image.shape[:2]
    if len(outlines) and rng.random() < 0.7:
        c = outlines[int(rng.integers(len(outlines)))].mean(axis=0)
        c = c + rng.normal(0, 30, 2)
    else:
        c = np.array([rng.uniform(0, w), rng.uniform(0, h)])
    sigma = float(rng.uniform(15, 90))
    peak = float(rng.uniform(40, 110))
    r = 3.5 * sigma
    x0, x1 = max(int(c[0] - r), 0), min(int(c[0] + r) + 1, w)
    y0, y1 = max(int(c[1] - r), 0), min(int(c[1] + r) + 1, h)
    if x1 <= x0 or y1 <= y0:
        return peak
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    blob = peak * np.exp(-((xx - c[0]) ** 2 + (yy - c[1]) ** 2) / (2 * sigma * sigma))
    roi = image[y0:y1, x0:x1].astype(np.float32) + blob[..., None]
    image[y0:y1, x0:x1] = np.clip(roi, 0, 255).astype(np.uint8)
    return peak


def render_sample(scene_seed: int, intr: CameraIntrinsics, plate: Plate) -> Sample:
    """Render scene ``scene_seed`` with its hard negatives and its labels (deterministic)."""
    spec, kind = draw_scene(scene_seed, intr, plate)
    view = render_scene(intr, plate, spec)
    image = view.image.copy()
    h, w = image.shape[:2]
    rng = np.random.default_rng([scene_seed, 0x0CC1])
    T = view.T_camera_plate
    outlines = circle_outlines_px(intr, plate, T) if kind != "absent" else np.zeros((0, 1, 2))
    occ_mask, n_occ = _occluders(rng, image, outlines)
    peak = _glare(rng, image, outlines)
    boxes, centres, idx, visible = [], [], [], []
    pts3 = np.asarray(plate.points_m, np.float64).reshape(plate.n_targets, -1)
    if pts3.shape[1] == 2:
        pts3 = np.hstack([pts3, np.zeros((plate.n_targets, 1))])
    centre_px = project_points(intr, T, pts3) if kind != "absent" else np.zeros((0, 2))
    for k in range(len(outlines)):
        poly = outlines[k]
        u0, v0 = poly.min(axis=0)
        u1, v1 = poly.max(axis=0)
        # visible fraction: of the filled outline, the part inside the image and not occluded
        pad = 2
        bu0, bv0 = math.floor(u0) - pad, math.floor(v0) - pad
        bw, bh = math.ceil(u1) + pad - bu0, math.ceil(v1) + pad - bv0
        m = np.zeros((bh, bw), np.uint8)
        cv2.fillPoly(m, [np.round((poly - [bu0, bv0]) * 4).astype(np.int32)], 1,
                     cv2.LINE_8, 2)
        total = int(m.sum())
        ys, xs = np.nonzero(m)
        gx, gy = xs + bu0, ys + bv0
        ok = (gx >= 0) & (gx < w) & (gy >= 0) & (gy < h)
        seen = ok.copy()
        seen[ok] = occ_mask[gy[ok], gx[ok]] < 128
        frac = float(seen.sum()) / max(total, 1)
        visible.append(frac)
        if frac < MIN_VISIBLE:
            continue
        # pixel centres are integers: the image spans -0.5 .. w - 0.5
        box = (max(u0, -0.5), max(v0, -0.5), min(u1, w - 0.5), min(v1, h - 0.5))
        boxes.append(box)
        centres.append(centre_px[k])
        idx.append(k)
    return Sample(image=image, boxes_px=np.asarray(boxes, np.float64).reshape(-1, 4),
                  centres_px=np.asarray(centres, np.float64).reshape(-1, 2),
                  target_index=np.asarray(idx, np.int64),
                  visible=np.asarray(visible, np.float64), spec=spec, kind=kind,
                  extras={"occluders": n_occ, "glare_peak_grey": peak})


def yolo_lines(sample: Sample) -> list[str]:
    """The label file's lines: ``0 cx cy w h`` normalised to the image (pixel edges)."""
    h, w = sample.image.shape[:2]
    lines = []
    for u0, v0, u1, v1 in sample.boxes_px:
        cx, cy = ((u0 + u1) / 2 + 0.5) / w, ((v0 + v1) / 2 + 0.5) / h
        lines.append(f"0 {cx:.6f} {cy:.6f} {(u1 - u0) / w:.6f} {(v1 - v0) / h:.6f}")
    return lines


def parse_yolo_labels(text: str, width: int, height: int) -> np.ndarray:
    """Inverse of :func:`yolo_lines`: K×4 (u0, v0, u1, v1) pixel-centre coordinates."""
    rows = [ln.split() for ln in text.splitlines() if ln.strip()]
    out = []
    for r in rows:
        cx, cy, bw, bh = (float(x) for x in r[1:5])
        cu, cv_ = cx * width - 0.5, cy * height - 0.5
        out.append((cu - bw * width / 2, cv_ - bh * height / 2,
                    cu + bw * width / 2, cv_ + bh * height / 2))
    return np.asarray(out, np.float64).reshape(-1, 4)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix (N×M) of xyxy boxes ``a`` (N×4) and ``b`` (M×4)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    ix0 = np.maximum(a[:, None, 0], b[None, :, 0])
    iy0 = np.maximum(a[:, None, 1], b[None, :, 1])
    ix1 = np.minimum(a[:, None, 2], b[None, :, 2])
    iy1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(ix1 - ix0, 0, None) * np.clip(iy1 - iy0, 0, None)
    aa = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    ab = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(aa[:, None] + ab[None, :] - inter, 1e-12)


def _match(preds: list[tuple[np.ndarray, np.ndarray]], gts: list[np.ndarray],
           thr: float) -> tuple[np.ndarray, np.ndarray]:
    """Scores and true-positive flags of all predictions at IoU ``thr`` (greedy by score,
    each ground-truth box matched at most once, to the unmatched box of highest IoU)."""
    scores, tps = [], []
    for (boxes, sc), gt in zip(preds, gts, strict=True):
        order = np.argsort(-np.asarray(sc), kind="stable")
        iou = box_iou(np.asarray(boxes)[order], gt)
        used = np.zeros(len(gt), bool)
        for r, i in enumerate(order):
            ok = False
            if len(gt):
                cand = np.where(used, -1.0, iou[r])
                j = int(np.argmax(cand))
                if cand[j] >= thr:
                    used[j] = True
                    ok = True
            scores.append(float(sc[i]))
            tps.append(ok)
    return np.asarray(scores), np.asarray(tps, bool)


def average_precision(scores: np.ndarray, tps: np.ndarray, n_gt: int) -> float:
    """Area under the interpolated precision–recall curve (101 recall points, as COCO and
    ultralytics)."""
    if n_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    tp = np.cumsum(tps[order])
    fp = np.cumsum(~tps[order])
    recall = tp / n_gt
    precision = tp / np.maximum(tp + fp, 1e-12)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[1.0], precision, [0.0]])
    mpre = np.flip(np.maximum.accumulate(np.flip(mpre)))
    x = np.linspace(0, 1, 101)
    return float(np.trapezoid(np.interp(x, mrec, mpre), x))


def evaluate_detections(preds: list[tuple[np.ndarray, np.ndarray]], gts: list[np.ndarray],
                        conf: float = 0.25) -> dict[str, float]:
    """Precision, recall, F1 (IoU 0.5, score ≥ ``conf``), mAP50 and mAP50-95 (mean over IoU
    0.50:0.05:0.95) of per-image predictions ``(boxes K×4 xyxy, scores K)`` against per-image
    ground-truth boxes (M×4), single class."""
    n_gt = int(sum(len(g) for g in gts))
    aps = []
    p = r = f1 = float("nan")
    for thr in np.linspace(0.5, 0.95, 10):
        sc, tp = _match(preds, gts, float(thr))
        aps.append(average_precision(sc, tp, n_gt))
        if thr == 0.5:
            keep = sc >= conf
            ntp = int(tp[keep].sum())
            npred = int(keep.sum())
            p = ntp / npred if npred else (1.0 if n_gt == 0 else 0.0)
            r = ntp / n_gt if n_gt else float("nan")
            f1 = 2 * p * r / (p + r) if (p + r) > 0 else 0.0
    return {"precision": p, "recall": r, "f1": f1, "map50": aps[0],
            "map50_95": float(np.mean(aps)), "n_gt": float(n_gt)}


def split_seeds(seed: int, n_train: int, n_val: int, n_test: int) -> dict[str, list[int]]:
    """Disjoint scene seeds of each split, drawn from ``seed`` (deterministic)."""
    rng = np.random.default_rng([seed, 0x5B17])
    total = n_train + n_val + n_test
    seeds: list[int] = []
    seen: set[int] = set()
    while len(seeds) < total:
        for s in rng.integers(0, 2**31 - 1, size=2 * total).tolist():
            if s not in seen:
                seen.add(s)
                seeds.append(int(s))
                if len(seeds) == total:
                    break
    return {"train": seeds[:n_train], "val": seeds[n_train:n_train + n_val],
            "test": seeds[n_train + n_val:]}


def resize_like_letterbox(image: np.ndarray, scale: float) -> np.ndarray:
    """Resize as :func:`rigd.vision.detect.letterbox` does (INTER_LINEAR), by ``scale``."""
    if scale == 1.0:
        return image
    h, w = image.shape[:2]
    return cv2.resize(image, (round(w * scale), round(h * scale)),
                      interpolation=cv2.INTER_LINEAR)


def write_dataset(out: Path, seed: int, n_train: int, n_val: int, n_test: int,
                  scale: float = 0.5, log_every: int = 200) -> dict[str, object]:
    """Render and write the whole data set; returns the manifest (also written)."""
    intr = load_camera_info(SIM_CAMERA_FILE)
    plate = load_plate(SIM_PLATE_FILE)
    seeds = split_seeds(seed, n_train, n_val, n_test)
    t0 = time.perf_counter()
    counts: dict[str, dict[str, int]] = {}
    done = 0
    for split in SPLITS:
        (out / "images" / split).mkdir(parents=True, exist_ok=True)
        (out / "labels" / split).mkdir(parents=True, exist_ok=True)
        c = {"images": 0, "targets": 0, "empty": 0}
        for s in seeds[split]:
            smp = render_sample(s, intr, plate)
            img = resize_like_letterbox(smp.image, scale)
            name = f"s{s:010d}"
            cv2.imwrite(str(out / "images" / split / f"{name}.png"), img,
                        [cv2.IMWRITE_PNG_COMPRESSION, 1])
            (out / "labels" / split / f"{name}.txt").write_text(
                "\n".join(yolo_lines(smp)) + ("\n" if len(smp.boxes_px) else ""))
            c["images"] += 1
            c["targets"] += len(smp.boxes_px)
            c["empty"] += int(len(smp.boxes_px) == 0)
            done += 1
            if log_every and done % log_every == 0:
                print(f"{done} images, {time.perf_counter() - t0:.0f} s", flush=True)
        counts[split] = c
    (out / "data.yaml").write_text(
        f"# rigd targets data set (tools/dataset.py --seed {seed})\n"
        f"path: {out.resolve()}\ntrain: images/train\nval: images/val\ntest: images/test\n"
        f"nc: 1\nnames:\n  0: target\n")
    manifest: dict[str, object] = {
        "seed": seed, "scale": scale, "sizes": {k: len(v) for k, v in seeds.items()},
        "counts": counts, "seeds": seeds, "min_visible": MIN_VISIBLE,
        "camera": str(SIM_CAMERA_FILE.name), "plate": str(SIM_PLATE_FILE.name),
        "render_seconds": round(time.perf_counter() - t0, 1),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return manifest


def main(argv: list[str] | None = None) -> int:
    """Command line: write the data set."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--train", type=int, default=2400)
    ap.add_argument("--val", type=int, default=240)
    ap.add_argument("--test", type=int, default=360)
    ap.add_argument("--scale", type=float, default=0.5,
                    help="image scale relative to the 1280×720 camera (labels are normalised)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    m = write_dataset(args.out, args.seed, args.train, args.val, args.test, args.scale)
    print(json.dumps({k: m[k] for k in ("sizes", "counts", "render_seconds")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
