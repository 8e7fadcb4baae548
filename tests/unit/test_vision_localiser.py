"""The ``mono`` localiser backend and ``rigd localise``."""

from __future__ import annotations

import io
import json
import math
import time
from pathlib import Path

import cv2
import numpy as np
import pydantic
import pytest

from rigd.calibration.camera import SIM_CAMERA_FILE, load_camera_info
from rigd.calibration.plate import SIM_PLATE_FILE, load_plate
from rigd.devices import Frame
from rigd.errors import ConfigError, LocaliseError
from rigd.mocks.render import plate_pose, render_plate_view
from rigd.vision.cli import localise_main
from rigd.vision.localiser import MonoLocaliser, MonoLocaliserSettings

INTR = load_camera_info(SIM_CAMERA_FILE)
PLATE = load_plate(SIM_PLATE_FILE)
T_TRUE = plate_pose(0.9, math.radians(25), math.radians(12), 0.8, (40, -30))
IMAGE = render_plate_view(INTR, PLATE, T_TRUE, seed=9, weather="overcast", noise_grey=2.0)


async def test_backend_detects_and_localises() -> None:
    s = MonoLocaliserSettings(driver="mono", plate_file=str(SIM_PLATE_FILE), timeout_s=10)
    async with MonoLocaliser("localiser", s) as loc:
        frame = Frame(t=time.monotonic(), seq=5, color=IMAGE)
        assert await loc.detect(frame, INTR) == 4
        pose = await loc.localise(frame, INTR)
        assert pose.frame_seq == 5 and pose.t == frame.t
        assert np.linalg.norm(pose.T_camera_plate[:3, 3] - T_TRUE[:3, 3]) < 1e-3
        assert len(pose.centres_px) == 4 and pose.reprojection_rms_px < 0.2
        with pytest.raises(LocaliseError, match="no colour image"):
            await loc.localise(Frame(t=0.0, seq=6), INTR)
        with pytest.raises(LocaliseError, match="saw 0 of 4"):
            await loc.localise(Frame(t=0.0, seq=7, color=np.zeros((720, 1280, 3), np.uint8)),
                               INTR)


async def test_backend_bad_plate_file(tmp_path: Path) -> None:
    s = MonoLocaliserSettings(driver="mono", plate_file=str(tmp_path / "none.toml"))
    with pytest.raises(ConfigError, match="plate file not found"):
        await MonoLocaliser("localiser", s).open()


def test_settings_validated() -> None:
    with pytest.raises(pydantic.ValidationError, match="model_file"):
        MonoLocaliserSettings(driver="mono", detector="onnx")
    with pytest.raises(pydantic.ValidationError, match="colour"):
        MonoLocaliserSettings(driver="mono", colour="red")  # type: ignore[call-arg]


def test_cli_json_and_exit_codes(tmp_path: Path) -> None:
    good = tmp_path / "a.png"
    cv2.imwrite(str(good), IMAGE)
    blank = tmp_path / "b.png"
    cv2.imwrite(str(blank), np.full((720, 1280, 3), 200, np.uint8))
    args = ["--camera", str(SIM_CAMERA_FILE), "--plate", str(SIM_PLATE_FILE), "--json"]
    out = io.StringIO()
    assert localise_main([str(good), *args], stdout=out) == 0
    rec = json.loads(out.getvalue())
    assert set(rec) == {"image", "ok", "T_camera_plate", "centres_px", "reprojection_rms_px",
                        "ms"}
    assert rec["ok"] is True and rec["image"] == str(good)
    T = np.asarray(rec["T_camera_plate"])
    assert T.shape == (4, 4) and np.linalg.norm(T[:3, 3] - T_TRUE[:3, 3]) < 1e-3
    assert len(rec["centres_px"]) == 4

    out = io.StringIO()
    ann = tmp_path / "ann"
    assert localise_main([str(good), str(blank), *args, "--annotate", str(ann)],
                         stdout=out) == 1
    lines = [json.loads(x) for x in out.getvalue().splitlines()]
    assert [x["ok"] for x in lines] == [True, False]
    assert "saw 0 of 4" in lines[1]["error"]
    assert (ann / "a.annotated.png").is_file() and (ann / "b.annotated.png").is_file()

    err = io.StringIO()
    assert localise_main([str(good), "--camera", str(tmp_path / "no.yaml"), "--plate",
                          str(SIM_PLATE_FILE)], stdout=io.StringIO(), stderr=err) == 2
    assert "no.yaml: camera file not found" in err.getvalue()
    assert localise_main([str(good)], stdout=io.StringIO(), stderr=io.StringIO()) == 2
    bad_plate = tmp_path / "p.toml"
    bad_plate.write_text("[plate]\ntarget_diameter_m = 0.03\ntargets_m = [[0, 0]]\n")
    err = io.StringIO()
    assert localise_main([str(good), "--camera", str(SIM_CAMERA_FILE), "--plate",
                          str(bad_plate)], stdout=io.StringIO(), stderr=err) == 2
    assert "at least 4 targets" in err.getvalue()


def test_cli_text_line(tmp_path: Path) -> None:
    good = tmp_path / "a.png"
    cv2.imwrite(str(good), IMAGE)
    out = io.StringIO()
    code = localise_main([str(good), str(tmp_path / "missing.png"), "--camera",
                          str(SIM_CAMERA_FILE), "--plate", str(SIM_PLATE_FILE)], stdout=out)
    assert code == 1
    first, second = out.getvalue().splitlines()
    assert first.startswith(f"{good}: ok t=[")
    assert "FAILED: cannot read image" in second
