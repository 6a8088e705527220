"""The cross-arm geometry helpers against closed-form values."""
from __future__ import annotations

import numpy as np
import pytest


def test_mounting_sigma_from_the_pole_axis_covariance():
    """The mounting normal's rotation about the arm: a pole-axis spread towards the camera moves it
    one for one (radians), a spread along the arm does not; no covariance gives None."""
    import math

    from polenet.crossarm.geometry import mounting_sigma_deg

    d, a = np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])
    s = math.radians(2.0)
    assert mounting_sigma_deg(d, a, None) is None
    toward = np.diag([0.0, 0.0, s * s])   # axis tipping forward/backward (about the arm)
    along = np.diag([s * s, 0.0, 0.0])    # axis leaning along the arm
    assert mounting_sigma_deg(d, a, toward) == pytest.approx(2.0, rel=1e-4)
    assert mounting_sigma_deg(d, a, along) == pytest.approx(0.0, abs=1e-6)
