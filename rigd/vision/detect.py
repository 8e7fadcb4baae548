"""Coarse stage: find the circular targets in a frame and return their boxes.

Two backends behind one :class:`Detector` interface:

* :class:`ContourDetector` needs no weights: it looks for dark, filled, elliptical blobs of
  plausible size surrounded by a light, even ring (the plate), and scores them.
* :class:`OnnxDetector` runs an ultralytics-format YOLO export with onnxruntime: the image is
  letterboxed exactly as ultralytics' ``LetterBox`` does, the output is decoded from the
  ``[1, 4 + nc, N]`` layout (boxes cx, cy, w, h then class scores) or the end-to-end
  ``[1, K, 6]`` layout (x1, y1, x2, y2, score, class), then score threshold, per-class NMS, and
  boxes mapped back to the image. Class names come from the model's ``names`` metadata.

Boxes are (u0, v0, u1, v1) in pixels of the (distorted) input image.
"""

from __future__ import annotations

import abc
import ast
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rigd.errors import BackendUnavailable, ConfigError, LocaliseError

#: ultralytics pads letterboxed images with this grey.
LETTERBOX_PAD = 114


@dataclass(frozen=True)
class Detection:
    """One detected target: box (u0, v0, u1, v1, px), score (0–1), class.

    ``ellipse`` is the contour detector's rough ellipse ((u, v), (width, height), angle_deg)
    in image pixels, or None for detectors that give boxes only.
    """

    box: tuple[float, float, float, float]
    score: float
    class_id: int = 0
    class_name: str = "target"
    ellipse: tuple[tuple[float, float], tuple[float, float], float] | None = None

    @property
    def centre(self) -> tuple[float, float]:
        """Rough centre (u, v), px: the ellipse's if known, else the box's."""
        if self.ellipse is not None:
            return self.ellipse[0]
        u0, v0, u1, v1 = self.box
        return ((u0 + u1) / 2, (v0 + v1) / 2)

    @property
    def diameter_px(self) -> float:
        """Rough diameter (px): the ellipse's major axis if known, else the longer box side
        (foreshortening shortens only the minor axis)."""
        if self.ellipse is not None:
            return max(self.ellipse[1])
        u0, v0, u1, v1 = self.box
        return max(u1 - u0, v1 - v0, 0.0)


def to_grey(image: np.ndarray) -> np.ndarray:
    """BGR (H×W×3) or grey (H×W) uint8 → grey uint8. Raises LocaliseError for other shapes."""
    if not isinstance(image, np.ndarray) or image.size == 0:
        raise LocaliseError("empty image")
    if image.dtype != np.uint8:
        raise LocaliseError(f"image must be uint8, got {image.dtype}")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    raise LocaliseError(f"image must be H×W grey or H×W×3 BGR, got shape {image.shape}")


class Detector(abc.ABC):
    """Coarse target detector."""

    @abc.abstractmethod
    def detect(self, image: np.ndarray) -> list[Detection]:
        """Targets in ``image`` (H×W×3 BGR or H×W grey uint8), best first.

        Raises LocaliseError for an unusable image."""


class ContourDetector(Detector):
    """Dark elliptical blobs of plausible size on a light, even surround.

    ``min_radius_px``/``max_radius_px`` bound the blob's semi-major axis; ``min_axis_ratio``
    the minor/major ratio (cos of the largest tilt seen); ``min_contrast_grey`` how much darker
    than its surround a blob must be (grey levels).
    """

    def __init__(self, *, min_radius_px: float = 4.0, max_radius_px: float = 120.0,
                 min_axis_ratio: float = 0.3, min_contrast_grey: float = 20.0,
                 max_detections: int = 12) -> None:
        if not 0 < min_radius_px < max_radius_px:
            raise ConfigError("contour detector: need 0 < min_radius_px < max_radius_px")
        self.min_radius_px = min_radius_px
        self.max_radius_px = max_radius_px
        self.min_axis_ratio = min_axis_ratio
        self.min_contrast_grey = min_contrast_grey
        self.max_detections = max_detections

    def detect(self, image: np.ndarray) -> list[Detection]:
        """See :meth:`Detector.detect`."""
        grey = to_grey(image)
        h, w = grey.shape
        block = int(2 * self.max_radius_px) | 1
        local = cv2.blur(grey, (block, block))
        # dark relative to the neighbourhood; the offset keeps flat noise out
        binary = cv2.compare(cv2.add(grey, 12), local, cv2.CMP_LT)
        binary = cv2.morphologyEx(binary, cv2.MORPH_OPEN,
                                  cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3)))
        contours, _ = cv2.findContours(binary, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
        amin = math.pi * self.min_radius_px**2 * self.min_axis_ratio
        amax = math.pi * self.max_radius_px**2
        out: list[Detection] = []
        for c in contours:
            area = cv2.contourArea(c)
            if area < amin or area > amax or len(c) < 5:
                continue
            (cu, cv_), (ew, eh), ang = cv2.fitEllipse(c)
            a, b = max(ew, eh) / 2, min(ew, eh) / 2
            if not (self.min_radius_px <= a <= self.max_radius_px) or b < self.min_axis_ratio * a:
                continue
            ell_area = math.pi * a * b
            if abs(area / ell_area - 1) > 0.12:
                continue
            hull = cv2.convexHull(c)
            if area / max(cv2.contourArea(hull), 1e-9) < 0.93:
                continue
            score = self._surround_score(grey, (cu, cv_), (ew, eh), ang)
            if score <= 0:
                continue
            r = 1.15 * a + 2
            box = (max(cu - r, 0.0), max(cv_ - r, 0.0), min(cu + r, w - 1.0), min(cv_ + r, h - 1.0))
            out.append(Detection(box=box, score=score,
                                 ellipse=((cu, cv_), (ew, eh), ang)))
        out.sort(key=lambda d: -d.score)
        return _suppress_nested(out)[: self.max_detections]

    def _surround_score(self, grey: np.ndarray, centre: tuple[float, float],
                        size: tuple[float, float], ang: float) -> float:
        """Score (0–1] of a blob: dark inside, light and even ring around it; 0 if not a target."""
        h, w = grey.shape
        R = 2.0 * max(size) / 2 + 3
        x0, y0 = int(max(centre[0] - R, 0)), int(max(centre[1] - R, 0))
        x1, y1 = int(min(centre[0] + R + 1, w)), int(min(centre[1] + R + 1, h))
        roi = grey[y0:y1, x0:x1]
        if roi.size == 0:
            return 0.0
        c = (centre[0] - x0, centre[1] - y0)
        inner = np.zeros(roi.shape, np.uint8)
        cv2.ellipse(inner, (c, (size[0] * 0.6, size[1] * 0.6), ang), 255, -1)
        ring = np.zeros(roi.shape, np.uint8)
        cv2.ellipse(ring, (c, (size[0] * 1.9, size[1] * 1.9), ang), 255, -1)
        cv2.ellipse(ring, (c, (size[0] * 1.3, size[1] * 1.3), ang), 0, -1)
        if not inner.any() or not ring.any():
            return 0.0
        mi, si = cv2.meanStdDev(roi, mask=inner)
        mr, sr = cv2.meanStdDev(roi, mask=ring)
        contrast = float(mr[0, 0] - mi[0, 0])
        if contrast < self.min_contrast_grey:
            return 0.0
        spread = float(sr[0, 0]) + float(si[0, 0])
        if spread > 0.3 * contrast:
            return 0.0
        return contrast / (contrast + 4 * spread)


def _suppress_nested(dets: list[Detection]) -> list[Detection]:
    """Drop detections whose centre lies inside a better one's box (nested contours)."""
    kept: list[Detection] = []
    for d in dets:
        cu, cv_ = d.centre
        if any(k.box[0] <= cu <= k.box[2] and k.box[1] <= cv_ <= k.box[3] for k in kept):
            continue
        kept.append(d)
    return kept


@dataclass(frozen=True)
class Letterbox:
    """How an image was letterboxed: scale ``gain`` then padding (left, top), px."""

    gain: float
    pad: tuple[int, int]
    shape: tuple[int, int]  # (height, width) of the network input


def letterbox(image: np.ndarray, new_shape: tuple[int, int]) -> tuple[np.ndarray, Letterbox]:
    """Resize and pad ``image`` (H×W×3) to ``new_shape`` (height, width) as ultralytics'
    ``LetterBox(auto=False, scale_fill=False, scaleup=True, center=True)`` does."""
    h0, w0 = image.shape[:2]
    nh, nw = new_shape
    r = min(nh / h0, nw / w0)
    unpad_w, unpad_h = round(w0 * r), round(h0 * r)
    dw, dh = (nw - unpad_w) / 2, (nh - unpad_h) / 2
    if (w0, h0) != (unpad_w, unpad_h):
        image = cv2.resize(image, (unpad_w, unpad_h), interpolation=cv2.INTER_LINEAR)
    top, bottom = round(dh - 0.1), round(dh + 0.1)
    left, right = round(dw - 0.1), round(dw + 0.1)
    out = cv2.copyMakeBorder(image, top, bottom, left, right, cv2.BORDER_CONSTANT,
                             value=(LETTERBOX_PAD, LETTERBOX_PAD, LETTERBOX_PAD))
    return out, Letterbox(gain=r, pad=(left, top), shape=(nh, nw))


def unletterbox_boxes(boxes: np.ndarray, lb: Letterbox, image_shape: tuple[int, int]) -> np.ndarray:
    """Map N×4 xyxy boxes from network-input pixels back to the image (ultralytics
    ``scale_boxes``: remove padding, divide by the gain, clip)."""
    h0, w0 = image_shape
    gain = min(lb.shape[0] / h0, lb.shape[1] / w0)
    padx = round((lb.shape[1] - w0 * gain) / 2 - 0.1)
    pady = round((lb.shape[0] - h0 * gain) / 2 - 0.1)
    b = boxes.astype(np.float64).copy()
    b[:, [0, 2]] -= padx
    b[:, [1, 3]] -= pady
    b /= gain
    b[:, [0, 2]] = b[:, [0, 2]].clip(0, w0)
    b[:, [1, 3]] = b[:, [1, 3]].clip(0, h0)
    return b


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy non-maximum suppression of N×4 xyxy ``boxes`` → indices kept, best first."""
    order = np.argsort(-scores, kind="stable")
    x0, y0, x1, y1 = boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3]
    area = np.maximum(x1 - x0, 0) * np.maximum(y1 - y0, 0)
    keep: list[int] = []
    while len(order):
        i = int(order[0])
        keep.append(i)
        rest = order[1:]
        iw = np.maximum(np.minimum(x1[i], x1[rest]) - np.maximum(x0[i], x0[rest]), 0)
        ih = np.maximum(np.minimum(y1[i], y1[rest]) - np.maximum(y0[i], y0[rest]), 0)
        inter = iw * ih
        iou = inter / np.maximum(area[i] + area[rest] - inter, 1e-12)
        order = rest[iou <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def parse_names(meta: dict[str, str]) -> dict[int, str] | None:
    """Class names from ultralytics ONNX metadata (``names`` = "{0: 'target', ...}")."""
    raw = meta.get("names")
    if raw is None:
        return None
    try:
        names = ast.literal_eval(raw)
    except (ValueError, SyntaxError) as exc:
        raise ConfigError(f"model metadata 'names' is not a dict literal: {raw!r}") from exc
    if isinstance(names, list):
        names = dict(enumerate(names))
    if not isinstance(names, dict):
        raise ConfigError(f"model metadata 'names' is not a dict: {raw!r}")
    return {int(k): str(v) for k, v in names.items()}


def decode_output(out: np.ndarray, nc: int | None, *, conf: float, iou: float,
                  max_det: int = 300) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decode a YOLO output → (boxes N×4 xyxy in network pixels, scores N, class ids N).

    ``[1, 4 + nc, N]``: cx, cy, w, h and nc class scores per anchor, then threshold and
    per-class NMS. ``[1, K, 6]`` (end-to-end export): x1, y1, x2, y2, score, class, already
    suppressed; only thresholded. Raises LocaliseError naming the shape for any other layout.
    """
    if out.ndim != 3 or out.shape[0] != 1:
        raise LocaliseError(f"model output shape {tuple(out.shape)} is not a YOLO detection "
                            "layout ([1, 4+nc, N] or [1, K, 6])")
    _, a, b = out.shape
    e2e = b == 6 and (nc is None or a != 4 + nc or a > b)
    if not e2e and (a < 5 or (nc is not None and a != 4 + nc) or a > b):
        want = f"[1, {4 + nc}, N]" if nc is not None else "[1, 4+nc, N]"
        raise LocaliseError(f"model output shape {tuple(out.shape)} is not a YOLO detection "
                            f"layout ({want} or [1, K, 6]); segmentation, pose and OBB "
                            "models are not supported")
    if e2e:
        d = out[0].astype(np.float64)
        d = d[d[:, 4] >= conf][:max_det]
        return d[:, :4], d[:, 4], d[:, 5].astype(np.int64)
    p = out[0].T.astype(np.float64)  # N × (4 + nc)
    cls_scores = p[:, 4:]
    cls = np.argmax(cls_scores, axis=1)
    score = cls_scores[np.arange(len(p)), cls]
    m = score >= conf
    p, cls, score = p[m], cls[m], score[m]
    boxes = np.stack([p[:, 0] - p[:, 2] / 2, p[:, 1] - p[:, 3] / 2,
                      p[:, 0] + p[:, 2] / 2, p[:, 1] + p[:, 3] / 2], axis=1)
    if len(boxes) == 0:
        return boxes.reshape(0, 4), score, cls
    # per-class NMS by offsetting each class far apart (as ultralytics does)
    offset = cls[:, None].astype(np.float64) * 7680.0
    keep = nms(boxes + offset, score, iou)[:max_det]
    return boxes[keep], score[keep], cls[keep]


class OnnxDetector(Detector):
    """An ultralytics YOLO ONNX export run with onnxruntime on the CPU.

    ``classes`` keeps only those class names (None keeps all); ``conf`` is the score threshold
    and ``iou`` the NMS overlap threshold. Raises ConfigError for a missing or unreadable model
    and LocaliseError for a model whose input or output is not a YOLO detection layout.
    """

    def __init__(self, model_file: str | Path, *, conf: float = 0.25, iou: float = 0.7,
                 classes: Sequence[str] | None = None, threads: int = 1) -> None:
        try:
            import onnxruntime as ort
        except ImportError as exc:
            raise BackendUnavailable(f"the onnx detector needs onnxruntime ({exc})") from exc
        path = Path(model_file)
        if not path.is_file():
            raise ConfigError(f"{path}: model file not found")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        try:
            self._session = ort.InferenceSession(str(path), opts,
                                                 providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise ConfigError(f"{path}: cannot load ONNX model ({exc})") from exc
        meta = self._session.get_modelmeta().custom_metadata_map
        self.names = parse_names(dict(meta))
        inp = self._session.get_inputs()[0]
        self._input = inp.name
        shape = list(inp.shape)
        if len(shape) != 4:
            raise LocaliseError(f"{path}: model input {inp.shape} is not NCHW")
        imgsz = self._imgsz(meta, shape)
        self.input_shape = imgsz
        outs = self._session.get_outputs()
        if len(outs) != 1:
            raise LocaliseError(f"{path}: model has {len(outs)} outputs; a YOLO detection "
                                "export has one (segmentation models are not supported)")
        self.conf, self.iou = conf, iou
        self.classes = None if classes is None else set(classes)
        self.path = path

    @staticmethod
    def _imgsz(meta: Any, shape: list[Any]) -> tuple[int, int]:
        if isinstance(shape[2], int) and isinstance(shape[3], int):
            return int(shape[2]), int(shape[3])
        raw = meta.get("imgsz")
        if raw is not None:
            v = ast.literal_eval(raw)
            if isinstance(v, int):
                return v, v
            return int(v[0]), int(v[1])
        return 640, 640

    def detect(self, image: np.ndarray) -> list[Detection]:
        """See :meth:`Detector.detect`."""
        if not isinstance(image, np.ndarray) or image.size == 0:
            raise LocaliseError("empty image")
        bgr = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image
        if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
            raise LocaliseError(f"image must be H×W×3 BGR uint8, got {bgr.shape} {bgr.dtype}")
        lb_img, lb = letterbox(bgr, self.input_shape)
        x = np.ascontiguousarray(lb_img[:, :, ::-1].transpose(2, 0, 1))[None].astype(np.float32)
        x /= 255.0
        out = self._session.run(None, {self._input: x})[0]
        nc = len(self.names) if self.names else None
        boxes, scores, cls = decode_output(np.asarray(out), nc, conf=self.conf, iou=self.iou)
        boxes = unletterbox_boxes(boxes, lb, bgr.shape[:2])
        dets = []
        for bx, s, c in zip(boxes, scores, cls, strict=True):
            name = self.names.get(int(c), str(int(c))) if self.names else str(int(c))
            if self.classes is not None and name not in self.classes:
                continue
            dets.append(Detection(box=(float(bx[0]), float(bx[1]), float(bx[2]), float(bx[3])),
                                  score=float(s), class_id=int(c), class_name=name))
        return dets
