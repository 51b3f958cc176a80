"""Benchmark: ``femflow batch`` serial vs Dask workers, resume and time-series cost.

A synthetic time-resolved recording (particles moving rigidly by
(1.2, −0.6) px/frame, ``size``² px, ``n_frames`` frames, 16-bit TIFF) is
processed four ways in one run, one after the other:

1. serial, in this process;
2. a local Dask cluster with ``workers`` single-threaded worker processes
   (cluster start-up included, since a user pays it);
3. a rerun of (1) into the same folder, where every pair is finished (the
   cost of a resume that has nothing to do: globbing, the manifest, the
   time series), once with and once without ``time_series`` — the
   difference is the cost of writing the netCDF and XDMF time series.

Reported: wall time of each, the serial/Dask ratio, whether the Dask
fields are bitwise identical to the serial ones, and the median
endpoint error against the known motion.  Timings are never asserted in
tests; on a 2-core machine shared with other jobs the ratio is pessimistic.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import femflow as ff  # noqa: E402
from femflow import io  # noqa: E402
from femflow.imaging import synthetic, write_image  # noqa: E402

STEP = (1.2, -0.6)


def make_recording(folder: Path, *, n_frames: int, size: int, seed: int = 0) -> list[Path]:
    rng = np.random.default_rng(seed)
    n = int(0.05 * (size + 8) ** 2)
    x0, y0 = rng.uniform(-4, size + 4, n), rng.uniform(-4, size + 4, n)
    paths = []
    for k in range(n_frames):
        im = synthetic.render_particles((size, size), x0 + k * STEP[0], y0 + k * STEP[1])
        p = folder / f"frame{k:04d}.tif"
        write_image(p, np.clip(im, 0, 1), bits=16)
        paths.append(p)
    return paths


def run(*, n_frames: int = 9, size: int = 128, workers: int = 2,
        method: str = "horn-schunck", seed: int = 0) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="bench-batch-"))
    rec = tmp / "rec"
    rec.mkdir()
    make_recording(rec, n_frames=n_frames, size=size, seed=seed)
    pattern = str(rec / "frame*.tif")
    opts = {"max_displacement": 2.0}

    def timed(**kw):
        t0 = time.perf_counter()
        res = ff.batch(pattern, method=method, **opts, **kw)
        return time.perf_counter() - t0, res

    t_serial, r_serial = timed(outdir=tmp / "serial")
    t_resume, r_resume = timed(outdir=tmp / "serial")
    t_noseries, _ = timed(outdir=tmp / "serial", time_series=False)
    t_dask, r_dask = timed(outdir=tmp / "dask", workers=workers)
    identical = True
    errors = []
    inner = (slice(8, -8), slice(8, -8))
    for name in r_serial.done:
        a = io.load_flow(tmp / "serial" / f"{name}.nc")
        b = io.load_flow(tmp / "dask" / f"{name}.nc")
        identical &= bool(np.array_equal(a.u, b.u) and np.array_equal(a.v, b.v))
        errors.append(float(np.median(np.hypot(a.u[inner] - STEP[0], a.v[inner] - STEP[1]))))
    n_pairs = len(r_serial.done)
    return {
        "n_pairs": n_pairs, "size": size, "workers": workers, "method": method,
        "serial_s": t_serial, "dask_s": t_dask, "resume_s": t_resume,
        "resume_no_series_s": t_noseries, "series_s": t_resume - t_noseries,
        "speedup": t_serial / t_dask, "identical": identical,
        "resume_skipped": len(r_resume.skipped), "median_endpoint_px": float(np.median(errors)),
        "cpus": os.cpu_count(), "load": os.getloadavg()[0],
    }


def to_markdown(r: dict) -> str:
    return (
        f"| {r['n_pairs']} pairs of {r['size']}² ({r['method']}) | wall time (s) |\n"
        "|---|---|\n"
        f"| serial, in process | {r['serial_s']:.1f} |\n"
        f"| Dask LocalCluster, {r['workers']} workers (start-up included) | {r['dask_s']:.1f} |\n"
        f"| rerun, everything finished ({r['resume_skipped']} skipped) | {r['resume_s']:.2f} |\n"
        f"| the same rerun without the time series | {r['resume_no_series_s']:.2f} |\n\n"
        f"Serial / Dask: **{r['speedup']:.2f}×**; Dask fields bitwise identical to serial: "
        f"**{r['identical']}**; time series (netCDF + XDMF) ≈ {r['series_s']:.2f} s; median "
        f"endpoint error {r['median_endpoint_px']:.3f} px.  Machine: {r['cpus']} cores, load "
        f"average {r['load']:.1f} at the start (shared with other jobs).\n"
    )


if __name__ == "__main__":
    print(to_markdown(run()))
