"""Heading wrap: the differences the estimator, the evaluation and the messages compute."""
import math

import numpy as np
import pytest

from bcmhe_ros.core.angles import wrap_angle


@pytest.mark.parametrize('a, expected', [(math.pi + 0.1, -math.pi + 0.1), (-math.pi - 0.1, math.pi - 0.1),
                                         (3 * math.pi - 0.2, math.pi - 0.2), (0.3, 0.3),
                                         (-7 * math.pi + 0.05, -math.pi + 0.05)])
def test_wrap_angle(a, expected):
    assert wrap_angle(a) == pytest.approx(expected, abs=1e-12)


def test_differences_straddling_pi_are_small():
    a = np.array([math.pi - 0.01, -math.pi + 0.01, 0.5])
    b = np.array([-math.pi + 0.01, math.pi - 0.01, 0.5 + 4 * math.pi])
    np.testing.assert_allclose(wrap_angle(a - b), [-0.02, 0.02, 0.0], atol=1e-12)
