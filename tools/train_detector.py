r"""Train rigd's coarse target detector on the CPU and export it as an ultralytics-layout ONNX.

The model ("TargetNet") is a compact anchor-free detector written here in PyTorch, trained from
scratch (no pretrained weights exist offline): a small CNN of dense 3×3 convolutions down to
stride 32, a small FPN back to stride 8, and one stride-8 head that predicts, per cell, a
target score and the box as distances (left, top, right, bottom) from the cell centre.
Training: cells near a box centre are positives (the cell holding the centre always), boxes by
GIoU loss, score by quality focal loss with the predicted box's IoU as the soft target (so the
score ranks boxes by how well they fit, as mAP50-95 wants), AdamW + cosine schedule, weight
EMA. Batches are random
320×320 crops (scale jitter, flips, 90° turns, brightness/contrast/blur) of the data set of
``tools/dataset.py``; the exported network takes the static letterboxed input ``--imgsz``
(default 384×640, the 1280×720 camera at gain 0.5) and outputs ``[1, 5, N]``: cx, cy, w, h in
input pixels and the sigmoid class score, the layout of an ultralytics detection export, with
ultralytics' metadata (``names`` = "{0: 'target'}", ``imgsz``, ``stride``, ``task``, …), so
:class:`rigd.vision.detect.OnnxDetector` loads it unchanged.

    python -m tools.train_detector --data /tmp/rigd_det/ds --out calibration/models \
        --iters 2400 --batch 12 --crop 256 --lr 4e-3 --val-every 800 --seed 0 --threads 1

Needs the ``train`` extra (torch); the daemon and its tests never import this file.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tools.dataset import NAMES, evaluate_detections, parse_yolo_labels

PAD = 114
STRIDE = 8


# ---------------------------------------------------------------------------------------------
# model


class ConvBnAct(nn.Sequential):
    """Conv → BatchNorm → SiLU."""

    def __init__(self, c1: int, c2: int, k: int = 3, s: int = 1, groups: int = 1) -> None:
        super().__init__(nn.Conv2d(c1, c2, k, s, k // 2, groups=groups, bias=False),
                         nn.BatchNorm2d(c2), nn.SiLU(inplace=True))


class Res(nn.Module):
    """Residual 3×3 block (c → c)."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.body = ConvBnAct(c, c, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x + body(x)."""
        return x + self.body(x)


class TargetNet(nn.Module):
    """Compact anchor-free single-class detector with a stride-8 head.

    Dense 3×3 convolutions (faster than depthwise ones on the CPU at these widths) down to
    stride 32, a top-down FPN to stride 8, one shared 3×3 head conv, 1×1 score and box convs.
    ``forward`` returns raw maps (score logits B×1×H×W, ltrb B×4×H×W in stride units) in
    training mode and the decoded ultralytics layout B×5×N (cx, cy, w, h px; score) in eval.
    """

    def __init__(self, width: tuple[int, ...] = (16, 24, 48, 64, 96), nc: int = 1) -> None:
        super().__init__()
        c1, c2, c3, c4, c5 = width
        self.stem = ConvBnAct(3, c1, 3, 2)                                  # /2
        self.s4 = ConvBnAct(c1, c2, 3, 2)                                   # /4
        self.s8 = nn.Sequential(ConvBnAct(c2, c3, 3, 2), Res(c3))           # /8
        self.s16 = nn.Sequential(ConvBnAct(c3, c4, 3, 2), Res(c4))          # /16
        self.s32 = nn.Sequential(ConvBnAct(c4, c5, 3, 2), Res(c5))          # /32
        self.lat4 = ConvBnAct(c5 + c4, c4, 1)
        self.p4 = Res(c4)
        self.lat3 = ConvBnAct(c4 + c3, c3, 1)
        self.p3 = Res(c3)
        self.head = ConvBnAct(c3, c3, 3)
        self.cls_out = nn.Conv2d(c3, nc, 1)
        self.box_out = nn.Conv2d(c3, 4, 1)
        self.nc = nc
        prior = 0.01
        assert self.cls_out.bias is not None
        nn.init.constant_(self.cls_out.bias, -math.log((1 - prior) / prior))

    def raw(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Score logits (B×nc×H×W) and ltrb distances (B×4×H×W, in stride units)."""
        x = self.s4(self.stem(x))
        c3 = self.s8(x)
        c4 = self.s16(c3)
        c5 = self.s32(c4)
        p4 = self.p4(self.lat4(torch.cat([F.interpolate(c5, size=c4.shape[-2:]), c4], 1)))
        p3 = self.p3(self.lat3(torch.cat([F.interpolate(p4, size=c3.shape[-2:]), c3], 1)))
        f = self.head(p3)
        return self.cls_out(f), F.softplus(self.box_out(f))

    def forward(self, x: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Raw maps when training, else B×(4+nc)×N decoded boxes and sigmoid scores."""
        logits, ltrb = self.raw(x)
        if self.training:
            return logits, ltrb
        b, _, h, w = ltrb.shape
        gy, gx = torch.meshgrid(torch.arange(h, dtype=ltrb.dtype),
                                torch.arange(w, dtype=ltrb.dtype), indexing="ij")
        gx = (gx.reshape(1, -1) + 0.5) * STRIDE
        gy = (gy.reshape(1, -1) + 0.5) * STRIDE
        d = ltrb.reshape(b, 4, -1) * STRIDE
        x0, y0, x1, y1 = gx - d[:, 0], gy - d[:, 1], gx + d[:, 2], gy + d[:, 3]
        box = torch.stack([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0], 1)
        return torch.cat([box, logits.reshape(b, self.nc, -1).sigmoid()], 1)


# ---------------------------------------------------------------------------------------------
# data


@dataclass
class Item:
    """One data-set image (path) and its boxes (K×4 xyxy, pixel-centre coordinates)."""

    path: Path
    boxes: np.ndarray


def read_image(path: Path) -> np.ndarray:
    """A BGR image from disk; raises FileNotFoundError if it cannot be read."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"{path}: cannot read image")
    return np.asarray(img)


def load_split(root: Path, split: str) -> list[Item]:
    """The images and labels of one split of a ``tools/dataset.py`` data set."""
    items = []
    for p in sorted((root / "images" / split).glob("*.png")):
        lab = root / "labels" / split / (p.stem + ".txt")
        h, w = read_image(p).shape[:2]
        items.append(Item(p, parse_yolo_labels(lab.read_text(), w, h)))
    return items


def _augment(img: np.ndarray, boxes: np.ndarray, rng: random.Random, crop: int,
             ) -> tuple[np.ndarray, np.ndarray]:
    """A crop×crop training crop (scale jitter, flips, 90° turns, photometric) and its boxes."""
    s = math.exp(rng.uniform(math.log(0.8), math.log(1.3)))
    h, w = img.shape[:2]
    if s != 1.0:
        img = cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_LINEAR)
        boxes = (boxes + 0.5) * s - 0.5
        h, w = img.shape[:2]
    if len(boxes) and rng.random() < 0.75:  # centre the crop near a target
        b = boxes[rng.randrange(len(boxes))]
        cx = (b[0] + b[2]) / 2 + rng.uniform(-0.4, 0.4) * crop
        cy = (b[1] + b[3]) / 2 + rng.uniform(-0.4, 0.4) * crop
    else:
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
    x0, y0 = round(cx - crop / 2), round(cy - crop / 2)
    out = np.full((crop, crop, 3), PAD, np.uint8)
    sx0, sy0 = max(x0, 0), max(y0, 0)
    sx1, sy1 = min(x0 + crop, w), min(y0 + crop, h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = img[sy0:sy1, sx0:sx1]
    bx = boxes - np.array([x0, y0, x0, y0], np.float64)
    if len(bx):
        area0 = (bx[:, 2] - bx[:, 0]) * (bx[:, 3] - bx[:, 1])
        bx = np.clip(bx, -0.5, crop - 0.5)
        area1 = (bx[:, 2] - bx[:, 0]) * (bx[:, 3] - bx[:, 1])
        bx = bx[(area1 > 0.6 * area0) & (area1 > 1)]
    # photometric: contrast about mid grey, brightness, per-channel gain, blur
    f: np.ndarray = out.astype(np.float32)
    f = (f - 128) * rng.uniform(0.7, 1.3) + 128 + rng.uniform(-30, 30)
    f *= np.array([rng.uniform(0.93, 1.07) for _ in range(3)], np.float32)
    if rng.random() < 0.2:
        f = np.asarray(cv2.GaussianBlur(f, (0, 0), rng.uniform(0.4, 1.2)))
    out = np.clip(f, 0, 255).astype(np.uint8)
    if rng.random() < 0.5:
        out = out[:, ::-1]
        bx = bx.copy()
        bx[:, [0, 2]] = crop - 1 - bx[:, [2, 0]]
    if rng.random() < 0.5:
        out = out[::-1]
        bx = bx.copy()
        bx[:, [1, 3]] = crop - 1 - bx[:, [3, 1]]
    if rng.random() < 0.3:  # 90° turn (transpose)
        out = out.transpose(1, 0, 2)
        bx = bx[:, [1, 0, 3, 2]]
    return np.ascontiguousarray(out), bx.reshape(-1, 4)


def to_tensor(bgr: np.ndarray) -> torch.Tensor:
    """H×W×3 BGR uint8 → 3×H×W RGB float in 0..1 (what OnnxDetector feeds)."""
    return torch.from_numpy(np.ascontiguousarray(bgr[:, :, ::-1].transpose(2, 0, 1))).float() / 255


# ---------------------------------------------------------------------------------------------
# loss


def assign(boxes: list[np.ndarray], h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Positive mask (B×H×W bool) and target boxes (B×H×W×4 xyxy, px) of the stride-8 grid.

    A cell is positive for a box if its centre lies within max(0.6 stride, 0.25 size) of the
    box centre along both axes and inside the box grown by half a stride; the cell holding the
    box centre always is. A cell claimed by two boxes goes to the smaller one."""
    n = len(boxes)
    pos = torch.zeros(n, h, w, dtype=torch.bool)
    tgt = torch.zeros(n, h, w, 4)
    area = torch.full((n, h, w), float("inf"))
    gx = (torch.arange(w, dtype=torch.float32) + 0.5) * STRIDE - 0.5
    gy = (torch.arange(h, dtype=torch.float32) + 0.5) * STRIDE - 0.5
    for i, bb in enumerate(boxes):
        for u0, v0, u1, v1 in bb:
            cx, cy, bw, bh = (u0 + u1) / 2, (v0 + v1) / 2, u1 - u0, v1 - v0
            rx, ry = max(0.6 * STRIDE, 0.25 * bw), max(0.6 * STRIDE, 0.25 * bh)
            mx = ((gx - cx).abs() <= rx) & (gx >= u0 - STRIDE / 2) & (gx <= u1 + STRIDE / 2)
            my = ((gy - cy).abs() <= ry) & (gy >= v0 - STRIDE / 2) & (gy <= v1 + STRIDE / 2)
            m = my[:, None] & mx[None, :]
            ci = min(max(int((cx + 0.5) // STRIDE), 0), w - 1)
            cj = min(max(int((cy + 0.5) // STRIDE), 0), h - 1)
            m[cj, ci] = True
            a = float(bw * bh)
            m &= area[i] > a
            area[i][m] = a
            pos[i][m] = True
            tgt[i][m] = torch.tensor([u0, v0, u1, v1], dtype=torch.float32)
    return pos, tgt


def giou(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """IoU and GIoU of paired xyxy boxes (N×4)."""
    ix0, iy0 = torch.maximum(a[:, 0], b[:, 0]), torch.maximum(a[:, 1], b[:, 1])
    ix1, iy1 = torch.minimum(a[:, 2], b[:, 2]), torch.minimum(a[:, 3], b[:, 3])
    inter = (ix1 - ix0).clamp(min=0) * (iy1 - iy0).clamp(min=0)
    aa = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    ab = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = aa + ab - inter + 1e-7
    iou = inter / union
    cx0, cy0 = torch.minimum(a[:, 0], b[:, 0]), torch.minimum(a[:, 1], b[:, 1])
    cx1, cy1 = torch.maximum(a[:, 2], b[:, 2]), torch.maximum(a[:, 3], b[:, 3])
    hull = (cx1 - cx0) * (cy1 - cy0) + 1e-7
    return iou, iou - (hull - union) / hull


def loss_fn(logits: torch.Tensor, ltrb: torch.Tensor, boxes: list[np.ndarray],
            ) -> tuple[torch.Tensor, dict[str, float]]:
    """Quality focal loss on the score + GIoU loss on positive boxes."""
    b, _, h, w = ltrb.shape
    pos, tgt = assign(boxes, h, w)
    gy, gx = torch.meshgrid(torch.arange(h, dtype=torch.float32),
                            torch.arange(w, dtype=torch.float32), indexing="ij")
    gx = (gx + 0.5) * STRIDE - 0.5
    gy = (gy + 0.5) * STRIDE - 0.5
    d = ltrb.permute(0, 2, 3, 1) * STRIDE
    pred = torch.stack([gx - d[..., 0], gy - d[..., 1], gx + d[..., 2], gy + d[..., 3]], -1)
    score_t = torch.zeros(b, h, w)
    npos = max(int(pos.sum()), 1)
    if pos.any():
        iou, g = giou(pred[pos], tgt[pos])
        l_box = (1 - g).sum() / npos
        score_t[pos] = iou.detach().clamp(min=0.05)
    else:
        l_box = ltrb.sum() * 0
    lg = logits[:, 0]
    p = lg.sigmoid()
    qfl = F.binary_cross_entropy_with_logits(lg, score_t, reduction="none") * \
        (score_t - p).abs().pow(2)
    l_cls = qfl.sum() / npos
    total = l_cls + 2.0 * l_box
    return total, {"cls": float(l_cls.detach()), "box": float(l_box.detach())}


# ---------------------------------------------------------------------------------------------
# evaluation (val, in training) and export


def letterbox_tensor(img: np.ndarray, imgsz: tuple[int, int]) -> tuple[torch.Tensor, int, int]:
    """Pad a data-set image (already at the network's gain) to ``imgsz`` as the letterbox
    does; returns the tensor and the (left, top) padding."""
    h, w = img.shape[:2]
    nh, nw = imgsz
    top, left = round((nh - h) / 2 - 0.1), round((nw - w) / 2 - 0.1)
    out = cv2.copyMakeBorder(img, top, nh - h - top, left, nw - w - left, cv2.BORDER_CONSTANT,
                             value=(PAD, PAD, PAD))
    return to_tensor(out), left, top


@torch.no_grad()
def validate(model: nn.Module, items: list[Item], imgsz: tuple[int, int],
             ) -> dict[str, float]:
    """mAP50, mAP50-95 (and P/R/F1 at 0.25) of ``model`` on the val items."""
    from rigd.vision.detect import decode_output

    model.eval()
    preds, gts = [], []
    for it in items:
        x, left, top = letterbox_tensor(read_image(it.path), imgsz)
        out = model(x[None]).numpy()
        boxes, scores, _ = decode_output(out, 1, conf=0.001, iou=0.7)
        boxes = boxes - np.array([left, top, left, top])
        preds.append((boxes, scores))
        gts.append(it.boxes)
    model.train()
    return evaluate_detections(preds, gts, conf=0.25)


def export_onnx(model: TargetNet, path: Path, imgsz: tuple[int, int], extra: dict[str, str],
                opset: int = 17) -> None:
    """Export the eval-mode model with a static 1×3×H×W input and ultralytics metadata."""
    import onnx

    model.eval()
    dummy = torch.zeros(1, 3, *imgsz)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.onnx")
    torch.onnx.export(model, (dummy,), str(tmp), input_names=["images"],
                      output_names=["output0"], opset_version=opset, dynamo=False,
                      do_constant_folding=True)
    m = onnx.load(str(tmp))
    meta = {
        "description": "rigd TargetNet coarse target detector (tools/train_detector.py)",
        "author": "rigd", "task": "detect", "batch": "1",
        "stride": str(32), "imgsz": str(list(imgsz)), "names": str(NAMES), **extra,
    }
    del m.metadata_props[:]
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
    tmp.unlink()


# ---------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """Train, validate, export; write model.json and MODEL.md next to the model."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="tools/dataset.py output folder")
    ap.add_argument("--out", type=Path, default=Path("calibration/models"))
    ap.add_argument("--name", default="targets_yolo")
    ap.add_argument("--iters", type=int, default=6000)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--crop", type=int, default=320)
    ap.add_argument("--imgsz", type=int, nargs=2, default=[384, 640], metavar=("H", "W"))
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (1: on a shared 2-core machine 2 threads thrashed)")
    ap.add_argument("--val-every", type=int, default=1000)
    ap.add_argument("--max-minutes", type=float, default=0.0,
                    help="stop early after this much training wall time (0: never); the "
                         "iterations done are recorded")
    args = ap.parse_args(argv)
    cmd = "python -m tools.train_detector " + " ".join(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    cv2.setNumThreads(1)
    torch.manual_seed(args.seed)
    rng = random.Random(args.seed)
    imgsz = (int(args.imgsz[0]), int(args.imgsz[1]))

    train = load_split(args.data, "train")
    val = load_split(args.data, "val")
    manifest = json.loads((args.data / "manifest.json").read_text())
    print(f"train {len(train)} images, val {len(val)}", flush=True)
    model = TargetNet()
    n_params = sum(p.numel() for p in model.parameters())
    print(f"TargetNet: {n_params} parameters", flush=True)
    ema = TargetNet()
    ema.load_state_dict(model.state_dict())
    ema.eval()
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=5e-4)
    warm = min(300, args.iters // 10)

    def lr_at(i: int) -> float:
        if i < warm:
            return args.lr * (i + 1) / warm
        return args.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * (i - warm)
                                                             / max(args.iters - warm, 1))))

    cache: dict[Path, np.ndarray] = {}
    t0 = time.perf_counter()
    best: tuple[float, dict[str, torch.Tensor] | None, dict[str, float]] = (-1.0, None, {})
    history = []
    model.train()
    done = 0
    for it in range(args.iters):
        if args.max_minutes and time.perf_counter() - t0 > 60 * args.max_minutes:
            print(f"time limit: stopping after {it} iterations", flush=True)
            break
        done = it + 1
        for g in opt.param_groups:
            g["lr"] = lr_at(it)
        xs, bs = [], []
        for _ in range(args.batch):
            item = train[rng.randrange(len(train))]
            img = cache.get(item.path)
            if img is None:
                img = read_image(item.path)
                cache[item.path] = img
            a, b = _augment(img, item.boxes, rng, args.crop)
            xs.append(to_tensor(a))
            bs.append(b)
        out = model(torch.stack(xs))
        assert isinstance(out, tuple)
        loss, parts = loss_fn(out[0], out[1], bs)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        decay = 0.999 * (1 - math.exp(-(it + 1) / 500))
        with torch.no_grad():
            msd = model.state_dict()
            for k, v in ema.state_dict().items():
                if v.dtype.is_floating_point:
                    v.mul_(decay).add_(msd[k].detach(), alpha=1 - decay)
                else:
                    v.copy_(msd[k])
        if it % 50 == 0:
            print(f"it {it:5d} loss {float(loss):.4f} cls {parts['cls']:.4f} "
                  f"box {parts['box']:.4f} lr {lr_at(it):.5f} "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
        if (it + 1) % args.val_every == 0 or it + 1 == args.iters:
            m = validate(ema, val, imgsz)
            history.append({"iter": it + 1, **m})
            print(f"val @ {it + 1}: {json.dumps({k: round(v, 4) for k, v in m.items()})}",
                  flush=True)
            if m["map50_95"] > best[0]:
                best = (m["map50_95"], {k: v.clone() for k, v in ema.state_dict().items()}, m)
    if not history or history[-1]["iter"] != done:
        m = validate(ema, val, imgsz)
        history.append({"iter": done, **m})
        print(f"val @ {done}: {json.dumps({k: round(v, 4) for k, v in m.items()})}", flush=True)
        if m["map50_95"] > best[0]:
            best = (m["map50_95"], {k: v.clone() for k, v in ema.state_dict().items()}, m)
    train_s = time.perf_counter() - t0
    assert best[1] is not None
    ema.load_state_dict(best[1])
    path = args.out / f"{args.name}.onnx"
    export_onnx(ema, path, imgsz, {"train_seed": str(args.seed)})
    versions = {"python": platform.python_version(), "torch": torch.__version__,
                "numpy": np.__version__, "opencv": cv2.__version__}
    try:
        import onnx
        import onnxruntime
        versions["onnx"] = onnx.__version__
        versions["onnxruntime"] = onnxruntime.__version__
    except ImportError:
        pass
    info = {
        "model": path.name, "architecture": "TargetNet (tools/train_detector.py)",
        "parameters": n_params, "input": [1, 3, *imgsz], "output": "[1, 5, N] cx cy w h score",
        "stride": STRIDE, "names": NAMES, "command": cmd, "seed": args.seed,
        "iters": args.iters, "iters_done": done, "batch": args.batch, "crop": args.crop,
        "lr": args.lr,
        "threads": args.threads, "train_seconds": round(train_s, 1),
        "dataset": {"seed": manifest["seed"], "sizes": manifest["sizes"],
                    "counts": manifest["counts"], "scale": manifest["scale"],
                    "command": (f"python tools/dataset.py --out DIR --seed {manifest['seed']} "
                                f"--train {manifest['sizes']['train']} --val "
                                f"{manifest['sizes']['val']} --test "
                                f"{manifest['sizes']['test']} --scale {manifest['scale']}")},
        "val_best": best[2], "val_history": history, "versions": versions,
        "platform": platform.platform(), "size_bytes": path.stat().st_size,
    }
    (args.out / "model.json").write_text(json.dumps(info, indent=1) + "\n")
    write_model_md(args.out / "MODEL.md", info)
    print(f"exported {path} ({path.stat().st_size} bytes) in {train_s:.0f} s of training")
    return 0


def write_model_md(path: Path, info: dict[str, object]) -> None:
    """A human-readable card of the shipped model."""
    ds = info["dataset"]
    assert isinstance(ds, dict)
    vb = info["val_best"]
    assert isinstance(vb, dict)
    text = f"""# {info['model']} — rigd coarse target detector

Compact anchor-free detector (TargetNet, `tools/train_detector.py`), trained from scratch on
the CPU on rendered data (`tools/dataset.py`, the synthetic camera of `mocks/render.py`). Not
an ultralytics model, but its ONNX has the ultralytics detection layout and metadata, so
`rigd.vision.detect.OnnxDetector` loads it unchanged.

- input: `images` float32 {info['input']} (RGB, 0..1, letterboxed with grey 114; a 1280×720
  frame is scaled by 0.5 and padded 12 px top and bottom)
- output: `output0` [1, 5, N]: cx, cy, w, h (input pixels), sigmoid score of class 0
- metadata: `names` = "{{0: 'target'}}", `imgsz`, `stride`, `task` = detect, `batch` = 1
- parameters: {info['parameters']}; file size {info['size_bytes']} bytes
- data set: seed {ds['seed']}, sizes {ds['sizes']} (images per split; split by scene seed),
  labelled targets {ds['counts']}; images at scale {ds['scale']} of 1280×720
- training: {info['iters_done']} of {info['iters']} iterations × batch {info['batch']} crops
  of {info['crop']} px,
  AdamW lr {info['lr']}, cosine, EMA; seed {info['seed']}; {info['threads']} CPU threads;
  {info['train_seconds']} s of training
- best validation (EMA, val split, conf 0.25 for P/R/F1): {json.dumps(
    {k: round(float(v), 4) for k, v in vb.items()})}
- versions: {json.dumps(info['versions'])}; {info['platform']}

Reproduce:

```
python {ds['command'].removeprefix('python ')}
{info['command']}
```

Evaluate: `python bench/detector.py` (held-back test split, per weather, against the contour
detector; latency and pipeline frames/s).
"""
    path.write_text(text)


if __name__ == "__main__":
    sys.exit(main())
