"""Fine stage: the sub-pixel outline and centre of one circular target inside its box.

Steps (paper 000, Fig. 9, then our additions):

1. binarise the box (Otsu), morphology (open, close), the blob nearest the box centre and a
   first ellipse from its contour;
2. Canny edges near that ellipse, and a first ellipse fit to them;
3. sub-pixel edges from Zernike moments (Ghosal & Mehrotra 1993) with 7×7 masks, correlated
   with the grey image at each Canny pixel; an edge is kept only if its sub-pixel foot stays
   inside the centre pixel, its step is strong and its normal points away from the blob;
4. undistort the edge points (plumb_bob) into ideal pixel coordinates (``K`` without
   distortion), least-squares ellipse refit (Halir & Flusser's stable direct fit) with
   outlier rejection, and the conic's centre.

The centre of an imaged circle is not the image of the circle's centre; :func:`centre_bias_px`
gives that perspective bias from a pose so that the pose stage can remove it.

Units: pixels (OpenCV convention: integer coordinates are pixel centres); metres for the plate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from rigd.errors import LocaliseError

#: Zernike mask size (pixels); the unit disc of the moments has radius ZERNIKE_N / 2 pixels.
ZERNIKE_N = 7
#: Undistortion is iterated to this precision (normalised units) — far below the edge noise.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-12)


@dataclass(frozen=True)
class Ellipse:
    """An ellipse as an implicit conic ``[u v 1] C [u v 1]ᵀ = 0`` (3×3 symmetric), px."""

    C: np.ndarray

    @property
    def centre(self) -> tuple[float, float]:
        """Centre (u, v), px."""
        return conic_centre(self.C)

    def axes(self) -> tuple[float, float, float]:
        """(semi-major a, semi-minor b, angle of the major axis from +u) in px, px, rad."""
        C = self.C / (-np.linalg.det(self.C) / np.linalg.det(self.C[:2, :2]))
        A = C[:2, :2]
        w, v = np.linalg.eigh(A)
        w = np.maximum(w, 1e-300)
        a, b = 1 / math.sqrt(w[0]), 1 / math.sqrt(w[1])
        ang = math.atan2(v[1, 0], v[0, 0])
        return a, b, ang

    def points(self, n: int = 72) -> np.ndarray:
        """``n`` points on the ellipse (n×2, px)."""
        a, b, ang = self.axes()
        cu, cv = self.centre
        t = np.linspace(0, 2 * math.pi, n, endpoint=False)
        c, s = math.cos(ang), math.sin(ang)
        x, y = a * np.cos(t), b * np.sin(t)
        return np.stack([cu + c * x - s * y, cv + s * x + c * y], axis=1)


@dataclass(frozen=True)
class TargetFit:
    """The fine-stage result for one target.

    ``centre_px`` and ``ellipse`` are in ideal (undistorted) pixel coordinates of ``K``;
    ``first_ellipse`` is the Canny-based fit in the distorted image (cv2.fitEllipse form:
    ((u, v), (width, height), angle_deg)). ``edges_px`` are the accepted undistorted sub-pixel
    edge points; ``fit_rms_px`` their RMS distance to the ellipse.
    """

    centre_px: tuple[float, float]
    ellipse: Ellipse
    first_ellipse: tuple[tuple[float, float], tuple[float, float], float]
    edges_px: np.ndarray
    fit_rms_px: float
    box: tuple[float, float, float, float]


def conic_centre(C: np.ndarray) -> tuple[float, float]:
    """Centre (u, v) of the ellipse with conic matrix ``C``. Raises LocaliseError if none."""
    A = C[:2, :2]
    if abs(np.linalg.det(A)) < 1e-300:
        raise LocaliseError("degenerate conic (no centre)")
    c = -np.linalg.solve(A, C[:2, 2])
    return float(c[0]), float(c[1])


@lru_cache(maxsize=4)
def zernike_masks(n: int = ZERNIKE_N) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The n×n masks (Re Z11, Im Z11, Z20), pixel-cell integrals over the inscribed unit disc.

    Normalised so that for an ideal step of height k at distance l (unit-disc units) from the
    centre, whose bright side lies along angle φ: Z11 = (4/(3π)) k (1 − l²)^{3/2} e^{iφ} and
    Z20 / |Z11| = 3l/2.
    """
    ss = 40
    half = n / 2.0
    re = np.zeros((n, n))
    im = np.zeros((n, n))
    z20 = np.zeros((n, n))
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    for r in range(n):
        for c in range(n):
            u = (c - (n - 1) / 2 + offs)[None, :]
            v = (r - (n - 1) / 2 + offs)[:, None]
            x, y = u / half, v / half
            inside = (x * x + y * y) <= 1.0
            da = 1.0 / (ss * ss) / (half * half)
            re[r, c] = np.sum(np.where(inside, x, 0)) * da * 2 / math.pi
            im[r, c] = np.sum(np.where(inside, y, 0)) * da * 2 / math.pi
            z20[r, c] = np.sum(np.where(inside, 2 * (x * x + y * y) - 1, 0)) * da * 3 / math.pi
    return re, im, z20


def zernike_edges(grey: np.ndarray, pix: np.ndarray, *, n: int = ZERNIKE_N,
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel edge points at integer pixels ``pix`` (M×2, (u, v)) of ``grey`` (float).

    Returns (points M×2 px, step k M (grey levels), normal M×2 unit vectors toward the bright
    side). Pixels whose window leaves the image give NaN.
    """
    re, im, z20 = zernike_masks(n)
    h, w = grey.shape
    r = n // 2
    out = np.full((len(pix), 2), np.nan)
    k = np.full(len(pix), np.nan)
    nrm = np.full((len(pix), 2), np.nan)
    ok = (pix[:, 0] >= r) & (pix[:, 0] < w - r) & (pix[:, 1] >= r) & (pix[:, 1] < h - r)
    if not np.any(ok):
        return out, k, nrm
    p = pix[ok]
    win = np.lib.stride_tricks.sliding_window_view(grey, (n, n))
    patches = win[p[:, 1] - r, p[:, 0] - r].reshape(len(p), n * n)
    masks = np.stack([re.ravel(), im.ravel(), z20.ravel()], axis=1)
    m = patches @ masks
    zr, zi, z2 = m[:, 0], m[:, 1], m[:, 2]
    mag = np.hypot(zr, zi)
    with np.errstate(invalid="ignore", divide="ignore"):
        cphi, sphi = zr / mag, zi / mag
        l_unit = (2.0 / 3.0) * z2 / mag
        step = 3 * math.pi * mag / (4 * np.clip(1 - l_unit**2, 1e-6, None) ** 1.5)
    d = l_unit * (n / 2.0)
    out[ok, 0] = p[:, 0] + d * cphi
    out[ok, 1] = p[:, 1] + d * sphi
    k[ok] = step
    nrm[ok, 0] = cphi
    nrm[ok, 1] = sphi
    return out, k, nrm


def undistort_px(pts: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Distorted pixel points (N×2) → ideal pixel points of ``K`` (N×2), iterated to 1e-12."""
    if len(pts) == 0:
        return np.zeros((0, 2))
    src = np.ascontiguousarray(pts, np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(src, K, D, None, None, K, _UNDISTORT_CRITERIA).reshape(-1, 2)


def distort_px(pts: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Ideal pixel points of ``K`` (N×2) → distorted image pixels (N×2)."""
    if len(pts) == 0:
        return np.zeros((0, 2))
    Ki = np.linalg.inv(K)
    h = np.hstack([pts, np.ones((len(pts), 1))]) @ Ki.T
    out, _ = cv2.projectPoints(h.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    return np.asarray(out, np.float64).reshape(-1, 2)


def fit_ellipse_lsq(pts: np.ndarray) -> np.ndarray:
    """Direct least-squares ellipse fit (Halir & Flusser 1998) to N×2 points → conic 3×3.

    Raises LocaliseError for fewer than 6 points or when no ellipse fits.
    """
    if len(pts) < 6:
        raise LocaliseError(f"too few edge points for an ellipse ({len(pts)})")
    m = pts.mean(axis=0)
    s = float(np.sqrt(((pts - m) ** 2).sum(axis=1).mean())) or 1.0
    x = (pts[:, 0] - m[0]) / s
    y = (pts[:, 1] - m[1]) / s
    D1 = np.stack([x * x, x * y, y * y], axis=1)
    D2 = np.stack([x, y, np.ones_like(x)], axis=1)
    S1, S2, S3 = D1.T @ D1, D1.T @ D2, D2.T @ D2
    try:
        T = -np.linalg.solve(S3, S2.T)
    except np.linalg.LinAlgError as exc:
        raise LocaliseError("edge points are degenerate (collinear)") from exc
    M = S1 + S2 @ T
    M = np.array([M[2] / 2, -M[1], M[0] / 2])
    _w, v = np.linalg.eig(M)
    v = np.real(v)
    cond = 4 * v[0] * v[2] - v[1] ** 2
    idx = np.nonzero(cond > 0)[0]
    if len(idx) == 0:
        raise LocaliseError("edge points fit no ellipse")
    a1 = v[:, idx[0]]
    a = np.concatenate([a1, T @ a1])
    A, B, Cc, Dd, E, F = a
    Cn = np.array([[A, B / 2, Dd / 2], [B / 2, Cc, E / 2], [Dd / 2, E / 2, F]])
    S = np.array([[1 / s, 0, -m[0] / s], [0, 1 / s, -m[1] / s], [0, 0, 1]])
    C = S.T @ Cn @ S
    return C / np.linalg.norm(C)


def conic_distance(C: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Sampson (first-order geometric) distance of N×2 points to conic ``C``, px."""
    h = np.hstack([pts, np.ones((len(pts), 1))])
    Ch = h @ C
    f = np.sum(Ch * h, axis=1)
    g = 2 * Ch[:, :2]
    return np.asarray(f / np.maximum(np.hypot(g[:, 0], g[:, 1]), 1e-300))


def fit_ellipse_robust(pts: np.ndarray, iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """LSQ ellipse fit with rejection of points beyond 3 robust σ → (conic, inlier mask)."""
    keep = np.ones(len(pts), bool)
    C = fit_ellipse_lsq(pts)
    for _ in range(iterations):
        d = np.abs(conic_distance(C, pts))
        sigma = 1.4826 * float(np.median(d[keep])) if np.any(keep) else 0.0
        new = d <= max(3.0 * sigma, 0.03)
        if new.sum() < 6 or np.array_equal(new, keep):
            break
        keep = new
        C = fit_ellipse_lsq(pts[keep])
    return C, keep


def _first_ellipse(roi: np.ndarray) -> tuple[np.ndarray, tuple[tuple[float, float],
                                                               tuple[float, float], float], float]:
    """Binarise, morphology, nearest blob → (blob mask, cv2 ellipse, contrast in grey levels)."""
    u8 = roi if roi.dtype == np.uint8 else np.clip(roi, 0, 255).astype(np.uint8)
    thr, binary = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    binary = cv2.morphologyEx(binary, cv2.MORPH_OPEN, kernel)
    binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, kernel)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    h, w = roi.shape
    best = None
    best_score = -math.inf
    for c in contours:
        if len(c) < 6:
            continue
        area = cv2.contourArea(c)
        if area < 12:
            continue
        mo = cv2.moments(c)
        if mo["m00"] <= 0:
            continue
        cu, cv_ = mo["m10"] / mo["m00"], mo["m01"] / mo["m00"]
        dist = math.hypot(cu - (w - 1) / 2, cv_ - (h - 1) / 2) / max(w, h)
        score = area / (w * h) - 2.0 * dist
        if score > best_score:
            best, best_score = c, score
    if best is None:
        raise LocaliseError("no dark blob in the target box")
    ell = cv2.fitEllipse(best)
    dark = u8[binary > 0]
    light = u8[binary == 0]
    contrast = float(np.mean(light) - np.mean(dark)) if len(dark) and len(light) else 0.0
    del thr
    mask = np.zeros_like(binary)
    cv2.drawContours(mask, [best], -1, 255, -1)
    return mask, ((float(ell[0][0]), float(ell[0][1])), (float(ell[1][0]), float(ell[1][1])),
                  float(ell[2])), contrast


def _rescale_offsets(sub: np.ndarray, pix: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    """Undo the compression of Zernike offsets by blur.

    The step model assumes a sharp edge; on a blurred edge the estimated offset from the
    pixel centre is shrunk by a factor α < 1 (≈ 0.8 at σ = 0.8 px). The Canny pixels sample
    every offset, so α is the slope of estimated against true offsets, the latter taken from
    an ellipse fitted to the edges themselves; the offsets are then divided by α.
    """
    if len(sub) < 12:
        return sub
    z = np.sum((sub - pix) * nrm, axis=1)
    ph = np.hstack([pix.astype(np.float64), np.ones((len(pix), 1))])
    out = sub
    for _ in range(2):
        try:
            C = fit_ellipse_lsq(out)
        except LocaliseError:
            return sub
        # offset along the normal from each pixel centre to the ellipse (one Newton step)
        Ch = ph @ C
        F = np.sum(Ch * ph, axis=1)
        dF = 2 * np.sum(Ch[:, :2] * nrm, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -F / dF
        ok = np.isfinite(t) & (np.abs(t) < 1.0)
        denom = float(np.sum(t[ok] ** 2))
        if ok.sum() < 12 or denom <= 1e-12:
            return sub
        alpha = min(max(float(np.sum(z[ok] * t[ok]) / denom), 0.6), 1.2)
        out = pix + (z / alpha)[:, None] * nrm
    return out


def refine_target(grey: np.ndarray, box: tuple[float, float, float, float], K: np.ndarray,
                  D: np.ndarray, *, min_edges: int = 12, min_step_frac: float = 0.35,
                  ) -> TargetFit:
    """Fine stage for one target in ``grey`` (H×W, uint8 or float) inside ``box``
    (u0, v0, u1, v1, px, distorted image). ``K`` and ``D`` are the camera's intrinsics.

    Raises LocaliseError (with the reason) when the box holds no usable target.
    """
    h, w = grey.shape[:2]
    u0, v0, u1, v1 = box
    bw, bh = u1 - u0, v1 - v0
    if not (bw > 2 and bh > 2):
        raise LocaliseError(f"target box {box} is empty")
    pad = 0.25 * max(bw, bh) + 6
    x0, y0 = max(math.floor(u0 - pad), 0), max(math.floor(v0 - pad), 0)
    x1, y1 = min(math.ceil(u1 + pad) + 1, w), min(math.ceil(v1 + pad) + 1, h)
    if x1 - x0 < 8 or y1 - y0 < 8:
        raise LocaliseError(f"target box {box} is outside the image")
    roi8 = grey[y0:y1, x0:x1]
    if roi8.dtype != np.uint8:
        roi8 = np.clip(roi8, 0, 255).astype(np.uint8)
    roi = roi8.astype(np.float32)
    _, ell0, contrast = _first_ellipse(roi8)
    if contrast < 8:
        raise LocaliseError(f"target at {ell0[0]} has too little contrast ({contrast:.1f} grey)")
    # Canny edges in a band around the first ellipse, and a first fit to them
    lo = max(0.25 * contrast, 5.0)
    edges = cv2.Canny(roi8, lo, 2 * lo, L2gradient=True)
    band = np.zeros_like(edges)
    cv2.ellipse(band, (ell0[0], ell0[1], ell0[2]), 255, 5)
    pv, pu = np.nonzero(cv2.bitwise_and(edges, band))
    if len(pu) < min_edges:
        raise LocaliseError(f"target at {ell0[0]}: only {len(pu)} Canny edge pixels")
    pix = np.stack([pu, pv], axis=1)
    ell1 = cv2.fitEllipse(pix.astype(np.float32).reshape(-1, 1, 2))
    band[:] = 0
    cv2.ellipse(band, (ell1[0], ell1[1], ell1[2]), 255, 3)
    sel = band[pv, pu] > 0
    pix = pix[sel]
    # Zernike sub-pixel edges with the acceptance rules
    sub, step, nrm = zernike_edges(roi, pix)
    off = sub - pix
    cu, cv_ = ell1[0]
    radial = np.stack([sub[:, 0] - cu, sub[:, 1] - cv_], axis=1)
    radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
    facing = np.sum(radial * nrm, axis=1)
    good = (np.isfinite(off).all(axis=1) & (np.abs(off[:, 0]) <= 0.5)
            & (np.abs(off[:, 1]) <= 0.5) & (facing > math.cos(math.radians(30))))
    if np.any(good):
        kmed = float(np.median(step[good]))
        good &= (step >= min_step_frac * contrast) & (step >= 0.5 * kmed) & (step <= 2.0 * kmed)
    if good.sum() < min_edges:
        raise LocaliseError(f"target at ({x0 + cu:.1f}, {y0 + cv_:.1f}): only {int(good.sum())} "
                            "sub-pixel edges passed")
    sub, pix, nrm = sub[good], pix[good], nrm[good]
    sub = _rescale_offsets(sub, pix, nrm)
    pts = sub + np.array([x0, y0])
    und = undistort_px(pts, K, D)
    C, keep = fit_ellipse_robust(und)
    if keep.sum() < min_edges:
        raise LocaliseError("too many edge outliers on target")
    rms = float(np.sqrt(np.mean(conic_distance(C, und[keep]) ** 2)))
    centre = conic_centre(C)
    first = ((ell1[0][0] + x0, ell1[0][1] + y0), (float(ell1[1][0]), float(ell1[1][1])),
             float(ell1[2]))
    return TargetFit(centre_px=centre, ellipse=Ellipse(C), first_ellipse=first,
                     edges_px=und[keep], fit_rms_px=rms, box=box)


def circle_conic(centre_m: tuple[float, float], radius_m: float) -> np.ndarray:
    """The conic (3×3) of a circle in plate coordinates (m)."""
    cx, cy = centre_m
    return np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [-cx, -cy, cx * cx + cy * cy - radius_m**2]])


def imaged_circle(K: np.ndarray, T_camera_plate: np.ndarray, centre_m: tuple[float, float],
                  radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(conic of the imaged circle, image of the circle's centre) in ideal pixels of ``K``."""
    H = K @ np.column_stack([T_camera_plate[:3, 0], T_camera_plate[:3, 1],
                             T_camera_plate[:3, 3]])
    Hi = np.linalg.inv(H)
    C = Hi.T @ circle_conic(centre_m, radius_m) @ Hi
    p = H @ np.array([centre_m[0], centre_m[1], 1.0])
    return C, p[:2] / p[2]


def centre_bias_px(K: np.ndarray, T_camera_plate: np.ndarray, centres_m: np.ndarray,
                   radius_m: float) -> np.ndarray:
    """Perspective bias (N×2, px): centre of each imaged circle minus the image of its centre.

    Subtract it from a measured ellipse centre to get the image of the circle's centre.
    """
    out = np.zeros((len(centres_m), 2))
    for i, c in enumerate(centres_m):
        C, p = imaged_circle(K, T_camera_plate, (float(c[0]), float(c[1])), radius_m)
        out[i] = np.asarray(conic_centre(C)) - p
    return out
