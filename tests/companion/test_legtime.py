"""The leg-time correction learnt in flight (companion.legtime)."""

import numpy as np
import pytest

from companion.legtime import LegTimeModel


def test_no_legs_no_correction() -> None:
    assert LegTimeModel().coefficients() == (0.0, 0.0)
    assert LegTimeModel().correction_s(7.5) == 0.0


def test_it_learns_an_affine_overhead_and_the_ridge_fades_with_evidence() -> None:
    # ArduCopter-like: short legs slower than the trapezoid, long legs faster (measured: +0.7 s at 2.5 m,
    # −0.3 s at 10 m).
    rng = np.random.default_rng(0)
    truth = lambda d: 1.0 - 0.13 * d  # noqa: E731
    m = LegTimeModel()
    for d in rng.uniform(2.5, 11.0, 200):
        m.add(float(d), truth(float(d)) + float(rng.normal(0, 0.1)))
    c0, c1 = m.coefficients()
    assert c0 == pytest.approx(1.0, abs=0.08) and c1 == pytest.approx(-0.13, abs=0.012)
    few = LegTimeModel()
    few.add(10.0, -0.4)
    assert -0.4 < few.correction_s(10.0) < 0.0  # one leg: pulled towards no correction
