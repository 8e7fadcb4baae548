"""Camera and plate files: loading, saving and clear errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from rigd.calibration.camera import SIM_CAMERA_FILE, load_camera_info, save_camera_info
from rigd.calibration.plate import SIM_PLATE_FILE, load_plate
from rigd.errors import ConfigError


def test_sim_camera_loads() -> None:
    intr = load_camera_info(SIM_CAMERA_FILE)
    assert (intr.width, intr.height) == (1280, 720)
    assert intr.K[0, 0] == 910.0 and intr.K[1, 1] == 910.0
    assert intr.D.shape == (5,) and intr.distortion_model == "plumb_bob"


def test_camera_round_trip(tmp_path: Path) -> None:
    intr = load_camera_info(SIM_CAMERA_FILE)
    out = tmp_path / "cam.yaml"
    save_camera_info(out, intr, camera_name="x")
    back = load_camera_info(out)
    np.testing.assert_array_equal(back.K, intr.K)
    np.testing.assert_array_equal(back.D, intr.D)


def _write(tmp_path: Path, doc: object) -> Path:
    p = tmp_path / "cam.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def _sim_doc() -> dict:
    return yaml.safe_load(SIM_CAMERA_FILE.read_text())


def test_missing_camera_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nope.yaml.*not found"):
        load_camera_info(tmp_path / "nope.yaml")


def test_camera_missing_key_named(tmp_path: Path) -> None:
    doc = _sim_doc()
    del doc["camera_matrix"]
    with pytest.raises(ConfigError, match=r"cam.yaml.*camera_matrix"):
        load_camera_info(_write(tmp_path, doc))


def test_camera_wrong_matrix_size(tmp_path: Path) -> None:
    doc = _sim_doc()
    doc["camera_matrix"] = {"rows": 3, "cols": 3, "data": [1.0, 2.0, 3.0]}
    with pytest.raises(ConfigError, match=r"camera_matrix.*3×3"):
        load_camera_info(_write(tmp_path, doc))


def test_camera_unsupported_model(tmp_path: Path) -> None:
    doc = _sim_doc()
    doc["distortion_model"] = "equidistant"
    with pytest.raises(ConfigError, match=r"equidistant.*not supported"):
        load_camera_info(_write(tmp_path, doc))


def test_camera_bad_width(tmp_path: Path) -> None:
    doc = _sim_doc()
    doc["image_width"] = "wide"
    with pytest.raises(ConfigError, match="image_width"):
        load_camera_info(_write(tmp_path, doc))


def test_sim_plate_loads() -> None:
    plate = load_plate(SIM_PLATE_FILE)
    assert plate.n_targets == 4 and plate.target_diameter_m == pytest.approx(0.03)
    # the 120 × 80 mm rectangle maps onto itself under a half turn only
    assert [round(a, 9) for a in plate.symmetry_angles_rad] == [0.0, round(math.pi, 9)]


def _plate(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "plate.toml"
    p.write_text(body)
    return p


def test_plate_fewer_than_four(tmp_path: Path) -> None:
    p = _plate(tmp_path, "[plate]\ntarget_diameter_m = 0.03\n"
                         "targets_m = [[0, 0], [0.1, 0], [0, 0.1]]\n")
    with pytest.raises(ConfigError, match=r"plate.toml.*targets_m.*at least 4"):
        load_plate(p)


def test_plate_duplicates(tmp_path: Path) -> None:
    p = _plate(tmp_path, "[plate]\ntarget_diameter_m = 0.03\n"
                         "targets_m = [[0, 0], [0.1, 0], [0.1, 0], [0, 0.1]]\n")
    with pytest.raises(ConfigError, match=r"targets_m\[2\] duplicates"):
        load_plate(p)


def test_plate_bad_diameter(tmp_path: Path) -> None:
    p = _plate(tmp_path, "[plate]\ntarget_diameter_m = 0\n"
                         "targets_m = [[0, 0], [0.1, 0], [0.1, 0.1], [0, 0.1]]\n")
    with pytest.raises(ConfigError, match="target_diameter_m"):
        load_plate(p)


def test_plate_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_plate(tmp_path / "none.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_plate(_plate(tmp_path, "[plate\n"))
    with pytest.raises(ConfigError, match=r"unknown key plate.colour"):
        load_plate(_plate(tmp_path, "[plate]\ncolour = 1\n"))
