"""The shipped ONNX target detector and its data-set generator (no torch needed).

The model loads through OnnxDetector, names its class in the ultralytics metadata and finds the
four targets on rendered frames of every weather; the generator's labels match the rendered
ground truth; the train/val/test split shares no scene seed.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rigd.calibration.camera import SIM_CAMERA_FILE, load_camera_info
from rigd.calibration.plate import SIM_PLATE_FILE, load_plate
from rigd.mocks.render import WEATHERS, SceneSpec, plate_pose, project_points, render_scene
from rigd.vision.detect import OnnxDetector

# tools/ is importable here: tests/ is a package, so pytest puts the repository root on sys.path
from tools.dataset import (
    circle_outlines_px,
    parse_yolo_labels,
    render_sample,
    split_seeds,
    yolo_lines,
)

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "calibration" / "models" / "targets_yolo.onnx"


@pytest.fixture(scope="module")
def cam_plate():  # type: ignore[no-untyped-def]
    return load_camera_info(SIM_CAMERA_FILE), load_plate(SIM_PLATE_FILE)


@pytest.fixture(scope="module")
def detector() -> OnnxDetector:
    return OnnxDetector(MODEL, conf=0.25, threads=1)


def test_model_metadata_names_the_class(detector: OnnxDetector) -> None:
    assert detector.names == {0: "target"}
    onnx = pytest.importorskip("onnx")
    m = onnx.load(str(MODEL))
    meta = {p.key: p.value for p in m.metadata_props}
    assert meta["names"] == "{0: 'target'}"
    assert meta["task"] == "detect"
    assert "imgsz" in meta and "stride" in meta
    assert MODEL.stat().st_size < 5 * 1024 * 1024


@pytest.mark.parametrize("weather", WEATHERS)
def test_model_finds_the_four_targets(cam_plate, detector: OnnxDetector,  # type: ignore[no-untyped-def]
                                      weather: str) -> None:
    intr, plate = cam_plate
    T = plate_pose(0.9, math.radians(20), math.radians(10), 0.7, (60.0, -40.0))
    spec = SceneSpec(T_camera_plate=T, seed=1000 + WEATHERS.index(weather), weather=weather,
                     distractors=6)
    view = render_scene(intr, plate, spec)
    truth = project_points(intr, T, np.hstack([np.asarray(plate.targets_m),
                                               np.zeros((plate.n_targets, 1))]))
    dets = detector.detect(view.image)
    centres = np.array([d.centre for d in dets]).reshape(-1, 2)
    assert len(dets) >= 4
    # every target has a detection within a few pixels, and the four best are the targets
    for t in truth:
        assert np.min(np.linalg.norm(centres - t, axis=1)) < 4.0
    best4 = centres[:4]
    for c in best4:
        assert np.min(np.linalg.norm(truth - c, axis=1)) < 4.0


def test_labels_match_the_rendered_ground_truth(cam_plate) -> None:  # type: ignore[no-untyped-def]
    intr, plate = cam_plate
    checked = 0
    for seed in split_seeds(7, 6, 0, 0)["train"]:
        smp = render_sample(seed, intr, plate)
        if len(smp.boxes_px) == 0:
            continue
        outlines = circle_outlines_px(intr, plate, smp.spec.T_camera_plate)
        for box, centre, k in zip(smp.boxes_px, smp.centres_px, smp.target_index, strict=True):
            # the label is the bounding box of the projected outline (clipped to the image)
            o = outlines[k]
            assert box[0] == pytest.approx(max(o[:, 0].min(), -0.5))
            assert box[3] == pytest.approx(min(o[:, 1].max(), intr.height - 0.5))
            # and its centre is the projected circle centre within a pixel (unclipped boxes)
            if box[0] > 0 and box[1] > 0 and box[2] < intr.width - 1 and box[3] < intr.height - 1:
                c = np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])
                assert np.linalg.norm(c - centre) < 1.0
                checked += 1
        # YOLO text round trip
        back = parse_yolo_labels("\n".join(yolo_lines(smp)), intr.width, intr.height)
        np.testing.assert_allclose(back, smp.boxes_px, atol=1e-3)
    assert checked >= 4


def test_generator_is_deterministic(cam_plate) -> None:  # type: ignore[no-untyped-def]
    intr, plate = cam_plate
    a = render_sample(12345, intr, plate)
    b = render_sample(12345, intr, plate)
    assert np.array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.boxes_px, b.boxes_px)


def test_split_shares_no_scene_seed() -> None:
    s = split_seeds(2024, 2000, 200, 300)
    assert [len(s[k]) for k in ("train", "val", "test")] == [2000, 200, 300]
    tr, va, te = set(s["train"]), set(s["val"]), set(s["test"])
    assert len(tr) == 2000 and len(va) == 200 and len(te) == 300
    assert not (tr & va) and not (tr & te) and not (va & te)
    assert split_seeds(2024, 2000, 200, 300) == s
