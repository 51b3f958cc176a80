"""Property-based fuzzing of the public entry points (hypothesis).

Every generated input must give either a finite result of the right shape or
a ValueError/TypeError (OSError for unreadable files) whose message is not
empty: never garbage, a crash or an unexplained exception.  The methods are
taken from the registry, so a newly registered method is fuzzed too.
Sizes are tiny and the example counts fixed (60 per registered method,
250 detect, 150 track, 350 readers, 200 CLI: 1,190 cases with four methods),
so the whole module runs in well under a minute; ``derandomize=True`` makes
every run draw the same cases.
"""

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

import femflow as ff  # noqa: E402
from femflow import cli, ptv  # noqa: E402
from femflow.imaging import read_image, write_image  # noqa: E402

FUZZ = settings(deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])

DTYPES = [np.uint8, np.uint16, np.int16, np.int64, np.float32, np.float64, np.bool_]


def _expected_error(exc: BaseException, extra=()) -> None:
    """The only acceptable failures: ValueError/TypeError (+ ``extra``) with a message."""
    if not isinstance(exc, (ValueError, TypeError, *extra)):
        raise exc
    assert str(exc).strip(), f"{type(exc).__name__} without a message"


@st.composite
def images(draw, shape=None, *, max_side=20):
    """Arrays that are mostly sensible frames and sometimes nonsense."""
    if shape is None:
        ndim = draw(st.sampled_from([2, 2, 2, 2, 1, 3]))
        shape = tuple(draw(st.integers(1, max_side)) for _ in range(ndim))
        if ndim == 3 and draw(st.booleans()):
            shape = shape[:2] + (3,)
    kind = draw(st.sampled_from(["texture", "texture", "texture", "elements"]))
    if kind == "texture":  # a random particle-like texture in [0, 1], scaled to a dtype
        seed = draw(st.integers(0, 2**16))
        a = np.random.default_rng(seed).random(shape) ** 4
        dtype = draw(st.sampled_from([np.uint8, np.uint16, np.float64]))
        if dtype is np.uint8:
            return np.rint(a * 255).astype(np.uint8)
        if dtype is np.uint16:
            return np.rint(a * 65535).astype(np.uint16)
        return a
    dtype = draw(st.sampled_from(DTYPES))
    if np.dtype(dtype).kind == "f":
        elems = st.floats(allow_nan=True, allow_infinity=True, width=32)
    else:
        elems = None
    return draw(hnp.arrays(dtype, shape, elements=elems))


def _option_values():
    return st.one_of(st.none(), st.booleans(), st.integers(-3, 6),
                     st.floats(allow_nan=True, allow_infinity=True, width=32),
                     st.sampled_from(["auto", "", "x"]), st.just((16, 8)))


OPTION_NAMES = ["smoothness", "brightness", "levels", "scale_space", "max_displacement",
                "warps", "window_sizes", "overlaps", "no_such_option"]


@pytest.mark.parametrize("method", sorted(ff.METHODS))
@settings(FUZZ, max_examples=60)
@given(data=st.data())
def test_estimate_every_method(method, data):
    im1 = data.draw(images(), label="im1")
    same = data.draw(st.booleans(), label="same shape")
    im2 = data.draw(images(im1.shape if same else None), label="im2")
    opts = {}
    if data.draw(st.integers(0, 3), label="n options") == 0:
        name = data.draw(st.sampled_from(OPTION_NAMES), label="option")
        opts[name] = data.draw(_option_values(), label="value")
    if data.draw(st.integers(0, 5), label="mask?") == 0:
        opts["mask"] = data.draw(hnp.arrays(np.bool_, im1.shape), label="mask")
    try:
        flow = ff.estimate(im1, im2, method=method, **opts)
    except Exception as exc:  # noqa: BLE001 - checked by _expected_error
        _expected_error(exc)
        return
    assert flow.u.shape == np.shape(im1) == flow.v.shape
    assert np.all(np.isfinite(flow.u)) and np.all(np.isfinite(flow.v))
    for k, f in flow.fields.items():
        assert np.shape(f) == flow.u.shape, k


@settings(FUZZ, max_examples=250)
@given(image=images(max_side=24),
       method=st.sampled_from(["mask-correlation", "region-growing", "watershed"]),
       diameter=st.one_of(st.just(3.0), st.floats(-2, 12, width=32), st.just(np.nan)),
       mask_size=st.sampled_from([3, 5, 7, 4, 0]),
       threshold=st.one_of(st.none(), st.floats(-1, 2, width=32)))
def test_detect(image, method, diameter, mask_size, threshold):
    try:
        pts = ptv.detect(image, method=method, diameter=diameter, mask_size=mask_size,
                         threshold=threshold)
    except Exception as exc:  # noqa: BLE001
        _expected_error(exc)
        return
    pts = np.asarray(pts)
    assert pts.ndim == 2 and pts.shape[1] == 2 and np.all(np.isfinite(pts))
    h, w = image.shape
    assert np.all((pts[:, 0] >= -0.5) & (pts[:, 0] <= w - 0.5))
    assert np.all((pts[:, 1] >= -0.5) & (pts[:, 1] <= h - 0.5))


@st.composite
def point_sets(draw):
    d = draw(st.sampled_from([2, 2, 3, 1, 4]))
    n = draw(st.integers(0, 40))
    if draw(st.integers(0, 4)) == 0:
        return draw(hnp.arrays(np.float64, (n, d),
                               elements=st.floats(allow_nan=True, allow_infinity=True)))
    seed = draw(st.integers(0, 2**16))
    return np.random.default_rng(seed).uniform(0, 50, (n, d))


@settings(FUZZ, max_examples=150)
@given(p1=point_sets(), p2=point_sets(), shift=st.booleans(),
       smoothness=st.one_of(st.just(0.1), st.floats(-1, 10, width=32)),
       inlier_step=st.sampled_from([0.01, 0.05, 0.0, -1.0, 2.0]))
def test_track(p1, p2, shift, smoothness, inlier_step):
    if shift and p1.shape[1:] == (2,):
        p2 = p1 + np.array([1.0, -0.5])
    try:
        m = ptv.track(p1, p2, smoothness=smoothness, inlier_step=inlier_step, max_iter=30)
    except Exception as exc:  # noqa: BLE001
        _expected_error(exc)
        return
    n, d = p1.shape
    assert m.displacement.shape == (n, d) and m.target.shape == (n,) and m.inlier.shape == (n,)
    assert np.all(np.isfinite(m.displacement))
    assert np.all((m.target >= -1) & (m.target < len(p2)))


SUFFIXES = [".tif", ".png", ".bmp", ".pgm", ".jpg", ".npz", ""]


@settings(FUZZ, max_examples=350)
@given(data=st.data(), suffix=st.sampled_from(SUFFIXES), mode=st.sampled_from(
    ["bytes", "truncated", "valid", "empty"]), as_gray=st.booleans())
def test_image_readers(tmp_path_factory, data, suffix, mode, as_gray):
    folder = tmp_path_factory.mktemp("img", numbered=True)
    path = folder / f"f{suffix}"
    if mode == "valid" and suffix in (".tif", ".png", ".pgm", ".bmp"):
        a = data.draw(hnp.arrays(np.float64, st.tuples(st.integers(1, 12), st.integers(1, 12)),
                                 elements=st.floats(0, 1)), label="image")
        bits = 8 if suffix == ".bmp" else data.draw(st.sampled_from([8, 16]), label="bits")
        write_image(path, a, bits=bits)
        if mode == "truncated":
            path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    elif mode == "truncated" and suffix in (".tif", ".png"):
        write_image(path, np.random.default_rng(0).random((8, 8)))
        raw = path.read_bytes()
        path.write_bytes(raw[: data.draw(st.integers(0, len(raw) - 1), label="cut")])
    elif mode == "empty":
        path.write_bytes(b"")
    else:
        path.write_bytes(data.draw(st.binary(max_size=200), label="bytes"))
    try:
        im = read_image(path, as_gray=as_gray)
    except Exception as exc:  # noqa: BLE001
        _expected_error(exc, extra=(OSError,))
        return
    assert im.ndim == 2 and im.dtype == np.float64
    assert np.all(np.isfinite(im)) and im.min() >= 0 and im.max() <= 1


WORDS = ["estimate", "track", "batch", "synth", "--method", "horn-schunck", "magic",
         "--smoothness", "-1", "nan", "1e9", "--levels", "0", "--window", "8,4", "x,y",
         "--scale", "--dt", "0", "-o", "out.csv", "out.nc", "--workers", "--pairing", "pairs",
         "--size", "7", "--format", "vtu", "-q", "--y-up", "--mask", "missing.png"]


@settings(FUZZ, max_examples=200)
@given(words=st.lists(st.sampled_from(WORDS + ["FRAME", "JUNK", "PTS"]), min_size=0,
                      max_size=8))
def test_cli_never_shows_a_traceback(tmp_path_factory, capsys, words):
    folder = tmp_path_factory.mktemp("cli", numbered=True)
    frame, junk, pts = folder / "a.png", folder / "junk.tif", folder / "p.csv"
    write_image(frame, np.random.default_rng(1).random((12, 12)))
    junk.write_bytes(b"\x00\x01junk")
    np.savetxt(pts, np.random.default_rng(2).uniform(0, 10, (6, 2)), delimiter=",")
    subs = {"FRAME": str(frame), "JUNK": str(junk), "PTS": str(pts), "out.csv":
            str(folder / "out.csv"), "out.nc": str(folder / "out.nc")}
    argv = [subs.get(w, w) for w in words]
    if "synth" in argv:  # keep it small and inside the temp folder
        argv += ["--size", "16", "--out", str(folder / "o")]
    if "batch" in argv:
        argv += ["-o", str(folder / "b"), "-q"]
    try:
        code = cli.main(argv)
    except SystemExit as exc:  # argparse: usage errors
        code = exc.code
    err = capsys.readouterr().err
    assert "Traceback" not in err, (argv, err)
    assert isinstance(code, int)
    if code not in (0, 1):
        lines = [ln for ln in err.splitlines() if ln.strip().startswith("femflow")]
        assert len(lines) == 1, (argv, err)
