"""The estimate() dispatcher: memory guard before the work, every registered method."""

import numpy as np
import pytest

import femflow as ff
from femflow._validate import available_memory
from femflow.estimators import PEAK_BYTES_PER_PIXEL


def _pair(n=32):
    rng = np.random.default_rng(0)
    im = rng.random((n, n)) ** 4
    return im, np.roll(im, 1, axis=1)


@pytest.mark.parametrize("method", sorted(ff.METHODS))
def test_memory_guard_refuses_before_the_work(monkeypatch, method):
    im1, im2 = _pair()
    per_px = PEAK_BYTES_PER_PIXEL.get(method, max(PEAK_BYTES_PER_PIXEL.values()))
    monkeypatch.setenv("FEMFLOW_MEMORY_LIMIT", str(int(per_px * im1.size / 2)))
    with pytest.raises(MemoryError, match=r"needs about .* crop the region"):
        ff.estimate(im1, im2, method=method)


def test_memory_limit_parsing(monkeypatch):
    monkeypatch.setenv("FEMFLOW_MEMORY_LIMIT", "1.5G")
    assert available_memory() == int(1.5 * 2**30)
    monkeypatch.setenv("FEMFLOW_MEMORY_LIMIT", "500M")
    assert available_memory() == 500 * 2**20
    monkeypatch.setenv("FEMFLOW_MEMORY_LIMIT", "lots")
    with pytest.raises(ValueError, match="not a size"):
        available_memory()
    monkeypatch.delenv("FEMFLOW_MEMORY_LIMIT")
    assert available_memory() is None or available_memory() > 0


def test_a_generous_limit_lets_the_estimate_run(monkeypatch):
    im1, im2 = _pair()
    monkeypatch.setenv("FEMFLOW_MEMORY_LIMIT", "4G")
    flow = ff.estimate(im1, im2, method="horn-schunck", max_displacement=2)
    assert abs(np.median(flow.u[8:-8, 8:-8]) - 1.0) < 0.05


def test_confidence_map_is_computed_once_on_first_use():
    """A coarse-to-fine result computes its confidence map only when asked (a dropped
    Tikhonov step never is), once, and adds the time to ``info["timings"]``."""
    from femflow.estimators.coarse_to_fine import CoarseToFineResult

    calls = []

    def fn():
        calls.append(1)
        return np.full((4, 5), 0.5)

    z = np.zeros((4, 5))
    r = CoarseToFineResult(z, z, {}, {"timings": {"confidence": 0.0}}, confidence_fn=fn)
    assert not calls
    assert r.confidence.shape == (4, 5) and r.confidence is r.confidence and calls == [1]
    assert r.info["timings"]["confidence"] >= 0.0
    given = CoarseToFineResult(z, z, {}, confidence=np.ones((4, 5)))
    assert given.confidence.sum() == 20 and given.info == {}
    assert CoarseToFineResult(z, z, {}).confidence is None
