"""smoothness="auto" (GCV of the finest linearisation) against a λ sweep with known truth."""

import warnings

import numpy as np
import pytest

import femflow as ff
from femflow import flows
from femflow.imaging import synthetic as syn

SIZE = 128
SWEEP = (2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 1e-1)
#: auto's error may exceed the best λ of the sweep by at most this factor (measured on these
#: pairs: 1.05 at 2 % noise, 1.30 at 20 %; the default λ = 5e-3 is 1.68 at 20 %, λ = 2e-3 2.2)
FACTOR = 1.4


def _pair(noise: float):
    c = (SIZE - 1) / 2
    vortex = flows.LambOseen(center=(c, c), circulation=1.0, core_radius=SIZE / 6)
    yy, xx = np.mgrid[0:SIZE, 0:SIZE].astype(float)
    scale = 4.0 / np.hypot(*vortex.velocity(xx, yy)).max()

    def disp(x, y):
        u, v = vortex.velocity(np.asarray(x, float), np.asarray(y, float))
        return scale * u + 1.0, scale * v

    return syn.make_pair((SIZE, SIZE), disp, ppp=0.05, diameter=3.0, diameter_std=0.5,
                         noise=noise, seed=4242)


def _epe(f, p):
    sel = np.zeros(p.u.shape, bool)
    sel[12:-12, 12:-12] = True
    return float(np.hypot(f.u - p.u, f.v - p.v)[sel].mean())


def _run(p, lam, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        # one Tikhonov step: GCV's λ against the best fixed λ of the same functional
        return ff.estimate(p.im1, p.im2, method="horn-schunck", smoothness=lam,
                           tikhonov_steps=1, **kw)


@pytest.mark.parametrize("noise", [2.0, 20.0])
def test_auto_close_to_best_of_sweep(noise):
    p = _pair(noise)
    sweep = {lam: _epe(_run(p, lam), p) for lam in SWEEP}
    f = _run(p, "auto")
    chosen = f.info["smoothness"]
    best = min(sweep.values())
    assert SWEEP[0] / 2 <= chosen <= SWEEP[-1] * 2
    assert _epe(f, p) <= FACTOR * best, (chosen, _epe(f, p), sweep)
    rec = f.info["auto_smoothness"]
    assert rec["smoothness"] == chosen and min(rec["lambdas"]) <= chosen <= max(rec["lambdas"])
    assert f.info["options"]["smoothness"] == "auto"


def test_auto_smooths_noisy_pairs_more():
    """GCV's λ grows with the noise: with the quadratic data term 0.0087 → 0.0169 (20 %
    noise); the default's robust data term takes part of the noise off the data term
    itself (0.0087 → 0.0128, with a lower error: 0.268 against 0.281 px)."""
    quadratic = [_run(_pair(n), "auto", robust_data=None).info["smoothness"]
                 for n in (0.0, 20.0)]
    assert quadratic[1] > 1.5 * quadratic[0], quadratic
    default = [_run(_pair(n), "auto").info["smoothness"] for n in (0.0, 20.0)]
    assert default[1] > 1.1 * default[0], default


def test_fixed_smoothness_reported_and_bad_values_refused():
    p = _pair(2.0)
    assert _run(p, 1e-2).info["smoothness"] == 1e-2
    with pytest.raises(ValueError, match="auto"):
        ff.estimate(p.im1, p.im2, smoothness="automatic")
    with pytest.raises(ValueError, match="integration"):
        ff.estimate(p.im1, p.im2, smoothness="auto", integration=2.0)
