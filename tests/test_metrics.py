"""Error measures: closed-form cases, invariances, masks/NaN policy, PTV scores, spectra."""

import numpy as np
import pytest

from femflow import metrics


def _fields(shape=(6, 8), seed=0):
    rng = np.random.default_rng(seed)
    return [rng.normal(size=shape) for _ in range(4)]


# --------------------------------------------------------------------------- angular error
def test_angular_error_closed_form_values():
    z = np.zeros((2, 2))
    # (1, 0, 1) vs (0, 0, 1): 45 degrees
    assert np.allclose(metrics.angular_error(z + 1, z, z, z), 45.0, atol=1e-12)
    # identical vectors: exactly 0
    u, v = np.full((2, 2), 3.7), np.full((2, 2), -1.2)
    assert np.all(metrics.angular_error(u, v, u, v) == 0.0)
    # (1, 1, 1) vs (-1, -1, 1): arccos(-1/3) = 109.47 degrees
    expect = np.degrees(np.arccos(-1.0 / 3.0))
    assert np.allclose(metrics.angular_error(z + 1, z + 1, z - 1, z - 1), expect, atol=1e-12)


def test_angular_error_matches_arccos_definition_and_is_symmetric():
    u, v, ut, vt = _fields((20, 30), seed=1)
    a = metrics.angular_error(u, v, ut, vt)
    cos = (u * ut + v * vt + 1) / np.sqrt((u**2 + v**2 + 1) * (ut**2 + vt**2 + 1))
    assert np.allclose(a, np.degrees(np.arccos(cos)), atol=1e-9)
    assert np.allclose(a, metrics.angular_error(ut, vt, u, v), atol=1e-12)
    assert np.all((a >= 0) & (a <= 180))


def test_angular_error_is_accurate_for_tiny_angles():
    # a clipped arccos returns exactly 0 here (cos rounds to 1); the true angle is atan(1e-9)
    z = np.zeros((1, 1))
    a = metrics.angular_error(z + 1e-9, z, z, z)
    assert a[0, 0] == pytest.approx(np.degrees(np.arctan(1e-9)), rel=1e-9)


# --------------------------------------------------------------------------- endpoint, summary
def test_endpoint_error_three_four_five():
    z = np.zeros((3, 3))
    e = metrics.endpoint_error(z + 3, z - 4, z, z)
    assert np.all(e == 5.0)


def test_summary_known_values():
    h, w = 10, 12
    ut, vt = np.full((h, w), 2.0), np.zeros((h, w))
    u, v = ut.copy(), vt.copy()
    u[: h // 2] += 0.3  # half the pixels: error vector (0.3, -0.4), |e| = 0.5
    v[: h // 2] -= 0.4
    s = metrics.summary(u, v, ut, vt)
    assert s["n"] == h * w
    assert s["endpoint_mean"] == pytest.approx(0.25)
    assert s["endpoint_std"] == pytest.approx(0.25)
    assert s["l1_mean"] == s["endpoint_mean"]
    assert s["l1_componentwise_mean"] == pytest.approx(0.35)
    assert s["relative_l1"] == pytest.approx(0.25 / 2.0)
    assert s["rms"] == pytest.approx(np.sqrt(0.125))
    ang = metrics.angular_error(u, v, ut, vt)
    assert s["angular_mean"] == pytest.approx(ang.mean())
    assert s["angular_std"] == pytest.approx(ang.std())
    assert set(s) == {"angular_mean", "angular_std", "endpoint_mean", "endpoint_std", "l1_mean",
                      "l1_componentwise_mean", "relative_l1", "rms", "n"}


def test_mask_restricts_evaluation_and_allows_nan_outside():
    u, v, ut, vt = _fields((8, 8), seed=2)
    mask = np.zeros((8, 8), dtype=bool)
    mask[2:6, 1:7] = True
    ut_marked = ut.copy()
    ut_marked[~mask] = np.nan  # e.g. a solid body marker outside the evaluated region
    s = metrics.summary(u, v, ut_marked, vt, mask=mask)
    ref = metrics.summary(u[2:6, 1:7], v[2:6, 1:7], ut[2:6, 1:7], vt[2:6, 1:7])
    assert s["n"] == mask.sum() == ref["n"]
    for k in ref:
        assert s[k] == pytest.approx(ref[k], rel=1e-12)
    e = metrics.endpoint_error(u, v, ut_marked, vt, mask=mask)
    assert np.all(np.isnan(e[~mask])) and np.all(np.isfinite(e[mask]))


@pytest.mark.parametrize("which", [0, 1, 2, 3])
def test_nan_in_evaluated_region_raises(which):
    arrs = _fields((5, 5), seed=3)
    arrs[which][2, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        metrics.summary(*arrs)
    with pytest.raises(ValueError, match="mask="):
        metrics.angular_error(*arrs)
    mask = np.ones((5, 5), dtype=bool)
    mask[2, 2] = False
    assert metrics.summary(*arrs, mask=mask)["n"] == 24


def test_bad_input_messages():
    u, v, ut, vt = _fields((4, 4))
    with pytest.raises(ValueError, match="same grid"):
        metrics.endpoint_error(u, v, ut[:3], vt)
    with pytest.raises(ValueError, match="2-D"):
        metrics.endpoint_error(u.ravel(), v, ut, vt)
    with pytest.raises(TypeError):
        metrics.endpoint_error("u", v, ut, vt)
    with pytest.raises(ValueError, match="excludes every pixel"):
        metrics.summary(u, v, ut, vt, mask=np.zeros((4, 4), dtype=bool))
    with pytest.raises(ValueError, match="shape"):
        metrics.summary(u, v, ut, vt, mask=np.ones((3, 4), dtype=bool))


def test_relative_l1_zero_truth_warns():
    z = np.zeros((3, 3))
    with pytest.warns(RuntimeWarning, match="relative_l1"):
        s = metrics.summary(z + 0.1, z, z, z)
    assert np.isnan(s["relative_l1"]) and s["endpoint_mean"] == pytest.approx(0.1)


# --------------------------------------------------------------------------- PTV
def test_yield_reliability_values_and_errors():
    assert metrics.yield_reliability(90, 100, 95) == pytest.approx((0.9, 90 / 95))
    assert metrics.yield_reliability(0, 10, 4) == (0.0, 0.0)
    with pytest.raises(ValueError, match="n_true_pairs is 0"):
        metrics.yield_reliability(0, 0, 5)
    with pytest.raises(ValueError, match="exceed"):
        metrics.yield_reliability(11, 10, 20)
    with pytest.raises(TypeError):
        metrics.yield_reliability(1.5, 10, 20)
    with pytest.raises(ValueError, match="≥ 0"):
        metrics.yield_reliability(-1, 10, 20)
    with pytest.warns(RuntimeWarning, match="reliability"):
        ey, er = metrics.yield_reliability(0, 10, 0)
    assert ey == 0.0 and np.isnan(er)


def test_ptv_scores_counts():
    true = np.array([0, 1, 2, 3, -1, 5, 6, -1])
    pred = np.array([0, 1, 7, -1, 4, 5, -1, -1])
    # reported: indices 0,1,2,4,5 (5); correct: 0,1,5 (3); true pairs: 6
    s = metrics.ptv_scores(pred, true)
    assert (s["n_reported"], s["n_correct"], s["n_true"]) == (5, 3, 6)
    assert s["yield"] == pytest.approx(3 / 6) and s["reliability"] == pytest.approx(3 / 5)
    inlier = np.array([True, False, True, True, False, True, True, True])
    s2 = metrics.ptv_scores(pred, true, reported_mask=inlier)
    # reported now 0,2,5 -> correct 0,5
    assert (s2["n_reported"], s2["n_correct"]) == (3, 2)
    perfect = metrics.ptv_scores(true, true)
    assert perfect["yield"] == 1.0 and perfect["reliability"] == 1.0


def test_ptv_scores_bad_input():
    with pytest.raises(TypeError, match="integer"):
        metrics.ptv_scores(np.array([0.0, 1.0]), np.array([0, 1]))
    with pytest.raises(ValueError, match="entries"):
        metrics.ptv_scores(np.array([0, 1]), np.array([0, 1, 2]))
    with pytest.raises(ValueError, match="-1"):
        metrics.ptv_scores(np.array([0, -2]), np.array([0, 1]))
    with pytest.raises(ValueError, match="reported_mask"):
        metrics.ptv_scores(np.array([0, 1]), np.array([0, 1]), reported_mask=np.array([1, 0]))


# --------------------------------------------------------------------------- spectra
def test_spectrum_of_a_sinusoid_peaks_at_its_wavenumber_and_keeps_energy():
    n, m, amp = 64, 5, 1.7
    x = np.arange(n)
    f = amp * np.sin(2 * np.pi * m * x / n)[None, :] * np.ones((n, 1))
    k, e = metrics.energy_spectrum(f)
    dk = k[0]
    assert dk == pytest.approx(2 * np.pi / n)
    assert k[np.argmax(e)] == pytest.approx(2 * np.pi * m / n)
    assert np.sum(e) * dk == pytest.approx(amp**2 / 2, rel=1e-12)  # Parseval, mean(f²)
    k2, e2 = metrics.energy_spectrum(f, spacing=0.5)  # wavenumbers scale with 1/spacing
    assert np.allclose(k2, 2 * k)
    assert np.sum(e2) * k2[0] == pytest.approx(amp**2 / 2, rel=1e-12)


def _power_law_field(n, alpha, seed):
    """Random-phase field whose shell spectrum is E(k) ∝ k^alpha (|F|² ∝ k^(alpha-1) in 2-D)."""
    rng = np.random.default_rng(seed)
    ky = np.fft.fftfreq(n)[:, None]
    kx = np.fft.fftfreq(n)[None, :]
    kk = np.hypot(ky, kx)
    kk[0, 0] = 1.0
    amp = kk ** ((alpha - 1) / 2)
    amp[0, 0] = 0.0
    coef = amp * np.exp(2j * np.pi * rng.random((n, n)))
    return np.real(np.fft.ifft2(coef))


def test_spectrum_slope_recovers_power_law():
    n = 256
    f = _power_law_field(n, -3.0, seed=4)
    k, e = metrics.energy_spectrum(f)
    slope = metrics.spectrum_slope(k, e, k[3], k[n // 4])
    assert slope == pytest.approx(-3.0, abs=0.1)
    # Parseval: energy inside the Nyquist circle + corners = mean square (mean is 0)
    assert np.sum(e) * k[0] <= np.mean(f**2) * (1 + 1e-12)
    assert np.sum(e) * k[0] > 0.95 * np.mean(f**2)


def test_hann_window_keeps_peak_and_energy_of_a_periodic_mode():
    n, m = 128, 9
    r, c = np.mgrid[0:n, 0:n]
    f = np.cos(2 * np.pi * m * (r + c) / n)  # |k| = 2π m √2 / n
    k, e = metrics.energy_spectrum(f, window="hann")
    assert abs(k[np.argmax(e)] - 2 * np.pi * m * np.sqrt(2) / n) <= k[0]
    assert np.sum(e) * k[0] == pytest.approx(0.5, rel=0.05)


def test_spectrum_bad_input():
    f = np.ones((8, 8))
    f[1, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        metrics.energy_spectrum(f)
    with pytest.raises(ValueError, match="spacing"):
        metrics.energy_spectrum(np.ones((8, 8)), spacing=0)
    with pytest.raises(ValueError, match="window"):
        metrics.energy_spectrum(np.ones((8, 8)), window="tukey")
    k = np.arange(1.0, 10.0)
    with pytest.raises(ValueError, match="widen"):
        metrics.spectrum_slope(k, k**-2, 3.2, 3.8)
    with pytest.raises(ValueError, match="> 0"):
        metrics.spectrum_slope(k, k * 0, 1, 9)


def test_spectrum_of_a_non_square_field():
    h, w, m = 32, 64, 6
    f = np.cos(2 * np.pi * m * np.arange(w) / w)[None, :] * np.ones((h, 1))
    k, e = metrics.energy_spectrum(f)
    assert k.size == w // 2 and k[0] == pytest.approx(2 * np.pi / w)
    assert k[np.argmax(e)] == pytest.approx(2 * np.pi * m / w)
    assert np.sum(e) * k[0] == pytest.approx(0.5, rel=1e-12)
    g = np.cos(2 * np.pi * 3 * np.arange(h) / h)[:, None] * np.ones((1, w))  # along the rows
    k, e = metrics.energy_spectrum(g)
    assert k[np.argmax(e)] == pytest.approx(2 * np.pi * 3 / h)
