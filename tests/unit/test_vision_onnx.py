"""The ONNX detector on small models built with onnx.helper: letterbox, both output layouts,
names from metadata, NMS, and a clear error for other layouts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from rigd.errors import ConfigError, LocaliseError  # noqa: E402
from rigd.vision.detect import OnnxDetector, decode_output, letterbox  # noqa: E402


def _model(path: Path, out: np.ndarray, names: str | None = "{0: 'target', 1: 'socket'}",
           imgsz: int = 640) -> Path:
    """A model whose output is ``out`` (constant) plus 0 × mean(input), so the input is used."""
    inp = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, imgsz, imgsz])
    outp = helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(out.shape))
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0),
        helper.make_node("Mul", ["m", "zero"], ["z"]),
        helper.make_node("Add", ["const", "z"], ["output0"]),
    ]
    inits = [numpy_helper.from_array(out.astype(np.float32), "const"),
             numpy_helper.from_array(np.zeros((), np.float32), "zero")]
    graph = helper.make_graph(nodes, "yolo_stub", [inp], [outp], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if names is not None:
        helper.set_model_props(model, {"names": names, "imgsz": f"[{imgsz}, {imgsz}]"})
    onnx.checker.check_model(model)
    p = path / "m.onnx"
    onnx.save(model, str(p))
    return p


def test_letterbox_matches_ultralytics() -> None:
    img = np.full((720, 1280, 3), 7, np.uint8)
    out, lb = letterbox(img, (640, 640))
    assert out.shape == (640, 640, 3)
    assert lb.gain == pytest.approx(0.5) and lb.pad == (0, 140)
    assert out[139, 320, 0] == 114 and out[140, 320, 0] == 7
    assert out[499, 320, 0] == 7 and out[500, 320, 0] == 114
    # odd padding: ultralytics rounds dh ∓ 0.1, so the extra row goes to the bottom
    out, lb = letterbox(np.zeros((480, 641, 3), np.uint8), (640, 640))
    assert lb.pad[1] == round((640 - round(480 * 640 / 641)) / 2 - 0.1)


def test_decoder_layout_4_plus_nc(tmp_path: Path) -> None:
    n = 50
    out = np.zeros((1, 6, n), np.float32)
    # a target box at image (600..680, 300..380): in letterbox space ×0.5, +140 in y
    out[0, :4, 0] = [320, 170 + 140, 40, 40]
    out[0, 4, 0] = 0.9
    out[0, :4, 1] = [321, 171 + 140, 40, 40]  # overlaps the first: suppressed by NMS
    out[0, 4, 1] = 0.8
    out[0, :4, 2] = [100, 300, 20, 20]  # a socket
    out[0, 5, 2] = 0.7
    out[0, :4, 3] = [400, 400, 20, 20]  # below the threshold
    out[0, 4, 3] = 0.1
    det = OnnxDetector(_model(tmp_path, out))
    assert det.names == {0: "target", 1: "socket"}
    dets = det.detect(np.zeros((720, 1280, 3), np.uint8))
    assert [d.class_name for d in dets] == ["target", "socket"]
    assert dets[0].box == pytest.approx((600, 300, 680, 380))
    assert dets[0].score == pytest.approx(0.9)
    only = OnnxDetector(_model(tmp_path, out), classes=["target"])
    assert len(only.detect(np.zeros((720, 1280, 3), np.uint8))) == 1


def test_decoder_end_to_end_layout(tmp_path: Path) -> None:
    out = np.zeros((1, 300, 6), np.float32)
    out[0, 0] = [300, 290, 340, 330, 0.95, 0]
    out[0, 1] = [10, 150, 30, 170, 0.5, 1]
    det = OnnxDetector(_model(tmp_path, out))
    dets = det.detect(np.zeros((720, 1280, 3), np.uint8))
    assert len(dets) == 2
    assert dets[0].box == pytest.approx((600, 300, 680, 380))
    assert dets[1].class_name == "socket"


def test_other_layout_rejected(tmp_path: Path) -> None:
    det = OnnxDetector(_model(tmp_path, np.zeros((1, 10, 3), np.float32)))
    with pytest.raises(LocaliseError, match=r"\(1, 10, 3\) is not a YOLO detection layout"):
        det.detect(np.zeros((720, 1280, 3), np.uint8))
    with pytest.raises(LocaliseError, match="not a YOLO detection layout"):
        decode_output(np.zeros((1, 2, 8400)), None, conf=0.25, iou=0.7)
    with pytest.raises(LocaliseError, match=r"\[1, 6, N\]"):
        decode_output(np.zeros((1, 38, 8400)), 2, conf=0.25, iou=0.7)


def test_missing_model_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="model file not found"):
        OnnxDetector(tmp_path / "none.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(ConfigError, match="cannot load ONNX model"):
        OnnxDetector(bad)
