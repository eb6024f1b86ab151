"""The viewer's map pyramid (dome.fit.pyramid): each level half the last, NaN-aware means, unit vectors kept unit."""
import numpy as np

from dome.fit.pyramid import half


def test_half_averages_blocks_ignoring_nans_and_keeps_unit_vectors_unit():
    a = np.arange(5 * 7 * 3, dtype=np.float32).reshape(5, 7, 3)
    a[0, 0] = np.nan
    h = half(a)
    assert h.shape == (3, 4, 3)                                       # odd sizes: the last row/column counts once more
    assert np.allclose(h[0, 0], np.nanmean(a[0:2, 0:2].reshape(-1, 3), axis=0))
    assert np.allclose(h[2, 3], a[4, 6])                              # a corner block of one pixel, four times
    allnan = np.full((2, 2, 3), np.nan, np.float32)
    assert np.isnan(half(allnan)).all()                               # no value: none made up
    rng = np.random.default_rng(1)
    n = rng.normal(size=(8, 8, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    assert np.allclose(np.linalg.norm(half(n, unit=True), axis=2), 1, atol=1e-5)
