"""Hand–eye calibration files: ``T_arm_base_camera`` as TOML.

```toml
[hand_eye]
# takes a point in the camera frame (OpenCV optical) to the arm base frame, metres
T_arm_base_camera = [[0, 0, 1, -0.45], [-1, 0, 0, 0], [0, -1, 0, 0.55], [0, 0, 0, 1]]
```
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from rigd.errors import ConfigError


def parse_hand_eye(doc: object, where: str = "<hand_eye>") -> np.ndarray:
    """Validate a decoded hand–eye document; returns the 4×4 ``T_arm_base_camera``.

    Raises ConfigError naming the file and key for a missing table, a wrong shape, a rotation
    that is not orthonormal with determinant +1, or a last row other than [0, 0, 0, 1]."""
    if not isinstance(doc, dict) or not isinstance(doc.get("hand_eye"), dict):
        raise ConfigError(f"{where}: [hand_eye]: missing table")
    table = doc["hand_eye"]
    unknown = set(table) - {"T_arm_base_camera", "method", "residual_m", "date"}
    if unknown:
        raise ConfigError(f"{where}: [hand_eye] {sorted(unknown)[0]}: unknown key")
    if "T_arm_base_camera" not in table:
        raise ConfigError(f"{where}: [hand_eye] T_arm_base_camera: missing key")
    try:
        T = np.asarray(table["T_arm_base_camera"], dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: [hand_eye] T_arm_base_camera: expected a 4×4 array of "
                          "numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ConfigError(f"{where}: [hand_eye] T_arm_base_camera: expected a 4×4 array of "
                          f"finite numbers, got shape {T.shape}")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise ConfigError(f"{where}: [hand_eye] T_arm_base_camera: last row must be [0, 0, 0, 1]")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ConfigError(f"{where}: [hand_eye] T_arm_base_camera: the rotation is not a proper "
                          "rotation (orthonormal, determinant +1)")
    return T


def load_hand_eye(path: str | Path) -> np.ndarray:
    """Read a hand–eye TOML file; returns ``T_arm_base_camera``. Raises ConfigError."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the hand-eye file: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return parse_hand_eye(doc, str(p))
