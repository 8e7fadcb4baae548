"""The windowed fine stage: a plate found before, followed from a prior pose.

While tracking, the coarse stage (a detector over the whole frame) and the matching are the
slow, and redundant, part: the prior pose (the last frame's, or a tracker's prediction) says
where each target's outline must be. For each target this module

1. predicts its imaged circle from the prior (:func:`~rigd.vision.subpixel.imaged_circle`) and
   cuts a window around it, wider by a margin that covers the motion since the prior and the
   prior's uncertainty (:func:`window_margin_px`);
2. re-centres the prediction on the dark blob in the window (Otsu threshold, the connected
   component nearest the prediction, whose area must match the predicted one);
3. refines its ellipse on the grey values (:func:`~rigd.vision.subpixel.fit_photometric`), the
   same fit the full pipeline ends with.

The pose stage then starts from the prior. Any target not where the prior says (no blob, a blob
of the wrong size or touching the window's edge, a failed fit) raises LocaliseError, and so
does a pose that left the windows: the caller falls back to the full pipeline.

Units: pixels (distorted image unless named ideal), metres, radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from rigd.calibration.plate import Plate
from rigd.errors import LocaliseError
from rigd.vision.pose import project_ideal, solve_ippe
from rigd.vision.subpixel import (
    SATURATED_GREY,
    Ellipse,
    distort_px,
    imaged_circle,
    undistort_px,
)

#: Blob area / predicted area outside this range means the window holds something else.
AREA_RANGE = (0.6, 1.6)


@dataclass(frozen=True)
class Window:
    """One target's prediction: its conic and centre (ideal px), its centre in the image,
    its predicted area (px²) and the window (x0, y0, x1, y1; image px, end exclusive)."""

    conic: np.ndarray
    centre_ideal: np.ndarray
    centre_px: np.ndarray
    area_px2: float
    box: tuple[int, int, int, int]


def window_margin_px(K: np.ndarray, T_prior: np.ndarray, plate: Plate, *, base_px: float,
                     sigma_t_m: float | None, sigma_r_rad: float | None,
                     sigmas: float = 3.0) -> float:
    """Margin (px) of each window beyond the predicted outline: ``base_px`` for the motion
    since the prior plus ``sigmas`` × the prior's 1σ uncertainty seen at the plate's range
    (a rotation moves a target by its distance from the plate origin times the angle)."""
    z = max(float(T_prior[2, 3]), 1e-3)
    reach = max(float(np.max(np.linalg.norm(plate.points_m, axis=1))), plate.radius_m)
    spread_m = (sigma_t_m or 0.0) + (sigma_r_rad or 0.0) * reach
    return base_px + sigmas * float(K[0, 0]) * spread_m / z


def predict_windows(K: np.ndarray, D: np.ndarray, T_prior: np.ndarray, plate: Plate,
                    margin_px: float, shape: tuple[int, int]) -> list[Window]:
    """The window of each target (plate order) under ``T_prior``. Raises LocaliseError if a
    target would be behind the camera or its window leaves the image."""
    h, w = shape
    out = []
    for i, c in enumerate(plate.targets_m):
        if float((T_prior[:3, :3] @ np.array([c[0], c[1], 0.0]) + T_prior[:3, 3])[2]) <= 0:
            raise LocaliseError(f"target {i}: the prior puts it behind the camera")
        C, _ = imaged_circle(K, T_prior, (float(c[0]), float(c[1])), plate.radius_m)
        ell = Ellipse(C / np.linalg.norm(C))
        a, b, _ = ell.axes()
        centre = np.asarray(ell.centre)
        cd = distort_px(centre[None], K, D)[0]
        r = a + margin_px + 3.0
        x0, y0 = math.floor(cd[0] - r), math.floor(cd[1] - r)
        x1, y1 = math.ceil(cd[0] + r) + 1, math.ceil(cd[1] + r) + 1
        if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
            raise LocaliseError(f"target {i}: its window leaves the image")
        out.append(Window(conic=ell.C, centre_ideal=centre, centre_px=cd,
                          area_px2=math.pi * a * b, box=(x0, y0, x1, y1)))
    return out


def recentre(grey: np.ndarray, win: Window, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """The window's conic (ideal px) moved onto the dark blob found in the window.

    Raises LocaliseError when no blob of the predicted size lies inside the window."""
    x0, y0, x1, y1 = win.box
    roi = grey[y0:y1, x0:x1]
    hot = roi >= SATURATED_GREY
    lo_area = AREA_RANGE[0]
    if hot.any():  # glare: threshold what is not saturated; the blob may have lost a bite
        roi = roi.copy()
        roi[hot] = np.uint8(np.percentile(roi[~hot], 75)) if (~hot).any() else 0
        lo_area = 0.35
    _, binary = cv2.threshold(roi, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    n, labels, stats, cents = cv2.connectedComponentsWithStats(binary, connectivity=8)
    del labels
    rw, rh = x1 - x0, y1 - y0
    want = win.centre_px - np.array([x0, y0])
    best, best_d = -1, math.inf
    for k in range(1, n):
        bx, by, bw, bh, area = (int(v) for v in stats[k])
        ratio = area / max(win.area_px2, 1e-9)
        if not lo_area <= ratio <= AREA_RANGE[1]:
            continue
        if bx == 0 or by == 0 or bx + bw >= rw or by + bh >= rh:
            continue  # cut by the window's edge: not wholly the target
        d = float(np.hypot(*(cents[k] - want)))
        if d < best_d:
            best, best_d = k, d
    if best < 0:
        raise LocaliseError(f"no blob of about {win.area_px2:.0f} px² in the window at "
                            f"({win.centre_px[0]:.0f}, {win.centre_px[1]:.0f}) px")
    found = undistort_px((cents[best] + np.array([x0, y0]))[None], K, D)[0]
    dx, dy = found - win.centre_ideal
    S = np.array([[1.0, 0.0, -dx], [0.0, 1.0, -dy], [0.0, 0.0, 1.0]])
    return np.asarray(S.T @ win.conic @ S)


def check_in_windows(K: np.ndarray, T: np.ndarray, plate: Plate, windows: list[Window],
                     margin_px: float) -> None:
    """Raise LocaliseError if the pose moved a target further from its prediction than the
    window allows (then the windows may have held something else)."""
    uv = project_ideal(K, T, plate.points_m)
    for i, (p, win) in enumerate(zip(uv, windows, strict=True)):
        d = float(np.hypot(*(p - win.centre_ideal)))
        if d > margin_px:
            raise LocaliseError(f"target {i} moved {d:.1f} px from the prior's prediction "
                                f"(window margin {margin_px:.1f} px)")


def poses_from_three(centres_px: np.ndarray, diameters_px: np.ndarray, plate: Plate,
                     K: np.ndarray, *, max_candidates: int = 4) -> list[np.ndarray]:
    """Rough plate poses (4×4, best first) from detections of which only some are targets
    (ideal-pixel centres M×2, best first, and major axes in px): every three whose sizes
    and spacing (at their mean depth, from their sizes: the major axis is
    foreshortening-free) fit the layout, for every assignment of three plate targets in the
    image's angular order, complete the fourth through the affine map the three define (the
    plate is small against its range, so perspective moves it by a pixel or two) and pose
    the four by IPPE; ranked by how well the pose predicts the three detections' sizes. For when one
    target is washed out: the fourth is then looked for where these poses put it
    (:func:`predict_windows`)."""
    m = min(len(centres_px), 10)
    if m < 3:
        return []
    f = float(K[0, 0])
    Ki = np.linalg.inv(K)
    pts = np.asarray(plate.points_m, np.float64)
    xy1 = np.hstack([pts[:, :2], np.ones((len(pts), 1))])
    c_all = np.asarray(centres_px[:m], np.float64)
    dia = np.maximum(np.asarray(diameters_px[:m], np.float64), 1e-6)
    z = f * plate.target_diameter_m / dia
    X = (np.hstack([c_all, np.ones((m, 1))]) @ Ki.T) * z[:, None]
    spacing = np.linalg.norm(pts[:, None, :2] - pts[None, :, :2], axis=2)
    lo, hi = float(spacing[spacing > 0].min()), float(spacing.max())
    found: list[tuple[float, np.ndarray]] = []
    n = plate.n_targets
    order = np.argsort(np.arctan2(pts[:, 1], pts[:, 0]))
    for i in range(m):
        for j in range(i + 1, m):
            for k in range(j + 1, m):
                idx = np.array([i, j, k])
                if dia[idx].max() / dia[idx].min() > 1.6:
                    continue
                # spacing at the three's mean depth: a size a few % off moves one depth by
                # more than the plate is wide
                Xm = X[idx] / z[idx, None] * float(np.mean(z[idx]))
                d3 = np.linalg.norm(Xm[:, None] - Xm[None], axis=2)
                if d3[d3 > 0].min() < 0.5 * lo or d3.max() > 1.5 * hi:
                    continue
                c = c_all[idx]
                img_order = idx[np.argsort(np.arctan2(c[:, 1] - c[:, 1].mean(),
                                                      c[:, 0] - c[:, 0].mean()))]
                for miss in range(n):
                    model = [int(t) for t in order if t != miss]
                    for shift in range(3):
                        dets = [int(img_order[(q + shift) % 3]) for q in range(3)]
                        found.extend(_completed(xy1, pts, model, dets, c_all, dia, K, plate))
    found.sort(key=lambda rt: rt[0])
    return [T for _, T in found[:max_candidates]]


def _completed(xy1: np.ndarray, pts: np.ndarray, model: list[int], dets: list[int],
               centres: np.ndarray, dia: np.ndarray, K: np.ndarray,
               plate: Plate) -> list[tuple[float, np.ndarray]]:
    """The poses (with their size misfit, the worst |log| ratio of a detection's diameter to
    the predicted one) of plate targets ``model`` seen at detections ``dets``, the other
    targets completed through the affine map the three define."""
    try:
        A = np.linalg.solve(xy1[model], centres[dets])
    except np.linalg.LinAlgError:
        return []
    img = xy1 @ A
    try:
        sols = solve_ippe(pts, img, K, refine=False)
    except LocaliseError:
        return []
    out = []
    for s in sols:
        zt = (pts[model] @ s.T[:3, :3].T + s.T[:3, 3])[:, 2]
        if np.any(zt <= 0):
            continue
        pred = float(K[0, 0]) * plate.target_diameter_m / zt
        out.append((float(np.max(np.abs(np.log(dia[dets] / pred)))), s.T))
    return out


#: Share of a window's predicted target (and its rim) that must be saturated for the target
#: to count as washed out by glare, and so be left out rather than fail the pass (then the
#: other three and its clean arc, if any, stand in for it; see Pipeline._pose_three). Small:
#: a highlight centred on the edge of a small target wipes out its blob or half its edge
#: while saturating only a few % of that area.
WASHED_OUT_FRAC = 0.03


def washed_out(grey: np.ndarray, win: Window) -> bool:
    """Whether glare saturates the target the window predicts (at least WASHED_OUT_FRAC of
    the pixels within 1.3× its predicted outline)."""
    x0, y0, x1, y1 = win.box
    roi = grey[y0:y1, x0:x1]
    a, b, ang = Ellipse(win.conic).axes()
    mask = np.zeros(roi.shape, np.uint8)
    cu, cv_ = win.centre_px[0] - x0, win.centre_px[1] - y0
    cv2.ellipse(mask, ((float(cu), float(cv_)), (2.6 * a, 2.6 * b), math.degrees(ang)), 255, -1)
    inside = mask > 0
    return bool(inside.any()) and float((roi[inside] >= SATURATED_GREY).mean()) >= WASHED_OUT_FRAC
