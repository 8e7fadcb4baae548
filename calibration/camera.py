"""Camera intrinsics files: ROS ``camera_info`` YAML ↔ :class:`rigd.devices.CameraIntrinsics`.

The format is the one ROS ``camera_calibration`` and OpenCV tools write::

    image_width: 1280
    image_height: 720
    camera_matrix: {rows: 3, cols: 3, data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]}
    distortion_model: plumb_bob
    distortion_coefficients: {rows: 1, cols: 5, data: [k1, k2, p1, p2, k3]}

Pixel coordinates follow OpenCV: integer (u, v) are pixel centres. Only the ``plumb_bob``
model (OpenCV's five-coefficient radial–tangential model) is supported.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from rigd.devices import CameraIntrinsics
from rigd.errors import ConfigError
from rigd.settings import read_text

#: The simulated camera shipped with rigd (1280×720, fx = fy = 910 px).
SIM_CAMERA_FILE = Path(__file__).with_name("sim_camera.yaml")
#: A berth's camera: the same sensor behind a 3× longer lens (for 1.2–3 m; see the file).
BERTH_CAMERA_FILE = Path(__file__).with_name("berth_camera.yaml")

SUPPORTED_MODELS = ("plumb_bob",)


def _matrix(doc: dict[str, Any], key: str, rows: int, cols: int | tuple[int, ...],
            where: str) -> np.ndarray:
    """Read a ROS ``{rows, cols, data}`` matrix ``key`` with the expected shape."""
    if key not in doc:
        raise ConfigError(f"{where}: missing key {key!r}")
    value = doc[key]
    if not isinstance(value, dict) or "data" not in value:
        raise ConfigError(f"{where}: {key!r} must be a mapping with 'rows', 'cols' and 'data'")
    try:
        data = np.asarray(value["data"], dtype=np.float64).ravel()
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {key}.data must be a list of numbers ({exc})") from exc
    allowed = (cols,) if isinstance(cols, int) else cols
    r = value.get("rows", rows)
    c = value.get("cols", data.size // max(rows, 1))
    if r != rows or c not in allowed or data.size != r * c:
        want = " or ".join(f"{rows}×{a}" for a in allowed)
        raise ConfigError(
            f"{where}: {key!r} must be {want}, got rows={r}, cols={c} with {data.size} values"
        )
    if not np.all(np.isfinite(data)):
        raise ConfigError(f"{where}: {key}.data holds a non-finite value")
    return data.reshape(r, c)


def _positive_int(doc: dict[str, Any], key: str, where: str) -> int:
    if key not in doc:
        raise ConfigError(f"{where}: missing key {key!r}")
    value = doc[key]
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ConfigError(f"{where}: {key!r} must be a positive integer, got {value!r}")
    return value


def parse_camera_info(doc: Any, where: str = "<camera_info>") -> CameraIntrinsics:
    """Validate a parsed ``camera_info`` document and build the intrinsics.

    ``where`` names the source in error messages. Raises ConfigError naming the key for a
    missing or malformed field, a matrix of the wrong size, a non-positive focal length or an
    unsupported distortion model.
    """
    if not isinstance(doc, dict):
        raise ConfigError(f"{where}: expected a YAML mapping, got {type(doc).__name__}")
    width = _positive_int(doc, "image_width", where)
    height = _positive_int(doc, "image_height", where)
    K = _matrix(doc, "camera_matrix", 3, 3, where)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ConfigError(f"{where}: camera_matrix focal lengths must be > 0, got "
                          f"fx={K[0, 0]}, fy={K[1, 1]}")
    if abs(K[2, 2] - 1.0) > 1e-9 or K[2, 0] != 0 or K[2, 1] != 0 or K[1, 0] != 0:
        raise ConfigError(f"{where}: camera_matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    model = doc.get("distortion_model", "plumb_bob")
    if model not in SUPPORTED_MODELS:
        raise ConfigError(f"{where}: distortion_model {model!r} is not supported "
                          f"(supported: {', '.join(SUPPORTED_MODELS)})")
    if "distortion_coefficients" in doc:
        D = _matrix(doc, "distortion_coefficients", 1, (4, 5), where).ravel()
        D = np.concatenate([D, np.zeros(5 - D.size)])
    else:
        raise ConfigError(f"{where}: missing key 'distortion_coefficients'")
    return CameraIntrinsics(width=width, height=height, K=K, D=D, distortion_model=model)


def load_camera_info(path: str | Path) -> CameraIntrinsics:
    """Load a ROS ``camera_info`` YAML file.

    Raises ConfigError naming the file (missing, unreadable, not YAML) and the key at fault.
    """
    p = Path(path)
    text = read_text(p, "camera file")
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML ({exc})") from exc
    return parse_camera_info(doc, str(p))


def camera_info_dict(intrinsics: CameraIntrinsics, camera_name: str = "camera") -> dict[str, Any]:
    """The ROS ``camera_info`` mapping of ``intrinsics`` (identity rectification)."""
    K = np.asarray(intrinsics.K, dtype=np.float64)
    D = np.asarray(intrinsics.D, dtype=np.float64).ravel()
    P = np.hstack([K, np.zeros((3, 1))])
    return {
        "image_width": int(intrinsics.width),
        "image_height": int(intrinsics.height),
        "camera_name": camera_name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": [float(x) for x in K.ravel()]},
        "distortion_model": intrinsics.distortion_model,
        "distortion_coefficients": {"rows": 1, "cols": int(D.size),
                                    "data": [float(x) for x in D]},
        "rectification_matrix": {"rows": 3, "cols": 3,
                                 "data": [float(x) for x in np.eye(3).ravel()]},
        "projection_matrix": {"rows": 3, "cols": 4, "data": [float(x) for x in P.ravel()]},
    }


def save_camera_info(path: str | Path, intrinsics: CameraIntrinsics,
                     camera_name: str = "camera") -> None:
    """Write ``intrinsics`` as a ROS ``camera_info`` YAML file.

    Raises ConfigError if the file cannot be written or the model is not supported.
    """
    if intrinsics.distortion_model not in SUPPORTED_MODELS:
        raise ConfigError(f"{path}: distortion_model {intrinsics.distortion_model!r} "
                          "is not supported")
    text = yaml.safe_dump(camera_info_dict(intrinsics, camera_name), sort_keys=False,
                          default_flow_style=None)
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write camera file ({exc})") from exc
