"""Check functions for notebook 01's exercises (simulator, masks, poses, perturbations).

Each `check_*` recomputes the answer with the library and raises AssertionError with a
hint when the reader's answer differs; it returns True when it matches.
"""

from __future__ import annotations

import numpy as np


def mask_pixels(obs: dict, name: str) -> int:
    """Pixels of instance `name` in the agentview segmentation `obs['seg']`."""
    if name not in obs["seg_names"]:
        raise ValueError(f"'{name}' is not an instance of this scene. Valid: {obs['seg_names']}")
    return int((obs["seg"] == obs["seg_names"].index(name)).sum())


def yaw_deg(obs: dict, name: str) -> float:
    """Heading (deg, in (-180, 180]) of the body x axis of `name` about world z, from its wxyz quaternion."""
    w, x, y, z = obs["object_poses"][name][3:]
    return float(np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))))


def check_mask_pixels(obs: dict, name: str, answer: int) -> bool:
    want = mask_pixels(obs, name)
    assert int(answer) == want, (f"{answer} pixels, but seg == seg_names.index('{name}') covers {want}: "
                                 "index seg_names to get the id, then count equal pixels")
    return True


def check_yaw(obs: dict, name: str, answer: float, tol: float = 1.0) -> bool:
    want = yaw_deg(obs, name)
    err = abs((float(answer) - want + 180) % 360 - 180)
    assert err <= tol, (f"{answer:.1f} deg, expected {want:.1f}: the quaternion is (w, x, y, z); "
                        "yaw = atan2(2(wz + xy), 1 - 2(y^2 + z^2))")
    return True


def check_pixel_free_axes(answer) -> bool:
    """Which perturbation axes leave the third-person pixels untouched? (only language)."""
    from .perturb import AXES

    got = set(answer)
    bad = got - set(AXES)
    assert not bad, f"not axes: {sorted(bad)}; valid: {list(AXES)}"
    assert got == {"language"}, ("every axis but one changes what the agentview camera sees; "
                                 "the robot axis moves the arm, layout adds objects, noise blurs the frame")
    return True
