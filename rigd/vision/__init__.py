"""Vision: coarse detection, sub-pixel refinement, pose."""
