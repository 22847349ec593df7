"""References carry exact derivatives (checked against finite differences) and are C^3."""

from __future__ import annotations

import numpy as np
import pytest

from eha_control.core.reference import Constant, PaperSine, SmoothStep, make_reference


@pytest.mark.parametrize('ref', [PaperSine(), PaperSine(0.01, 3.0, 4.0),
                                 SmoothStep(0.01, 0.2, 0.3, 0.002)])
def test_derivatives_match_finite_differences(ref) -> None:
    h = 1e-6
    for t in np.linspace(0.05, 0.9, 37):
        lo, hi, mid = ref.sample(t - h), ref.sample(t + h), ref.sample(t)
        for n in range(3):
            fd = (hi[n] - lo[n]) / (2 * h)
            assert fd == pytest.approx(mid[n + 1], rel=1e-5, abs=1e-6 * max(1.0, abs(mid[n + 1])))


def test_smooth_step_is_c3_at_both_ends() -> None:
    s = SmoothStep(0.01, 0.2, 0.3)
    for t in (0.2, 0.5):
        a, b = s.sample(t - 1e-12), s.sample(t + 1e-12)
        np.testing.assert_allclose(a, b, atol=1e-6)
    assert s.sample(1.0) == (0.01, 0.0, 0.0, 0.0)


def test_factory_and_errors() -> None:
    assert make_reference({'profile': 'constant', 'position': 0.003}) == Constant(0.003)
    with pytest.raises(ValueError, match='profile'):
        make_reference({'profile': 'ramp'})
