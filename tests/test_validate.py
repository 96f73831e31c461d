import numpy as np
import pytest

from hopperjam.validate import beverloo_fit


def test_beverloo_fit_recovers_synthetic_law():
    D = np.arange(6.0, 13.0)
    W = 1.3 * (D - 1.2) ** 1.5
    dW = 0.01 * W
    rng = np.random.default_rng(0)
    f = beverloo_fit(D, W + rng.normal(size=D.size) * dW, dW)
    assert f["C"] == pytest.approx(1.3, abs=3 * f["dC"] + 1e-9)
    assert f["k"] == pytest.approx(1.2, abs=3 * f["dk"] + 1e-9)
    assert f["b"] == pytest.approx(1.5, abs=3 * f["db"] + 1e-9)
