"""Peak memory of ``icgd reconstruct`` and of a worker job against the float32 amplitudes.

Run: ``python tests/benchmarks/bench_memory.py [--scan S | --gib G] [--detector K]
[--formats ...] [--runners cli worker] [--schedule all|short] [--folder DIR --keep]``.

Writes counted (Poisson, uint16) patterns of a bright-field disc on a ``S × S`` scan with a
``K × K`` detector as ``.npy``, Merlin ``.mib`` and HDF5 (the benchmark writes each itself, in
blocks; ``--gib G`` picks the largest ``S`` whose uint16 frames fit ``G`` GiB, e.g. ``--gib 2``:
a 256 × 256 scan of 128² frames, 2 GiB, 4 GiB of amplitudes). Each file is then reconstructed
by each runner in a fresh process tree, and the tree's peak RSS (``VmHWM``, read by
``getrusage(RUSAGE_CHILDREN)`` in a parent made for that run alone) is measured:

- ``cli``: ``icgd reconstruct FILE --config C --out R``;
- ``worker``: the file registered as a ready dataset and a job queued in a real SQLite job
  store (``worker.store``, as the service leaves them), then ``python -m worker`` (the
  supervisor, which runs the job in its own child process, as in production) until the job
  ends, then SIGTERM; the peak is the largest of the supervisor and the job's child (which also
  analyses the result and writes its store, previews and report after the run).

Per format and runner it prints the amplitude bytes (``S² K² × 4``), the job's memory estimate
(``icgd_core.memory.estimate_job_memory``, which the worker's child checks against its limit
before loading: a job it refuses fails, and the row says so), the peak RSS, the ratio
``peak / (amplitudes + 200 MB)`` and whether the peak is within the target ``1.5 × amplitudes
+ 200 MB``; a peak above the estimate, which should bound it, is flagged. The last line is
``peak_rss_over_data=<worst ratio>`` (``inf`` when a run failed).

The schedule is short, since the peak comes from the load, the engine's plan (the patterns
become amplitudes in place) and the first iterations; later iterations allocate nothing new.
``all`` runs every stage once (A 1, B 2, C 3, final 1: ePIE, constrained GD with the object
deformed, plain GD and the HPF, the restart from B); ``short`` (for the large files, where one
iteration takes about half a minute on two cores) runs stages 1 and 2 once each (A 1, B 2,
C 2, final 0, HPF off: one ePIE iteration at fixed positions, one with the constrained position
update and the deformation), dropping stage 3 and 4, which add only object-sized arrays (a few
MB here). Calibration is on (it reads every pattern). ``engine.upsample`` is fixed at 1: ``auto``
may choose 2 on these patterns, which doubles the probe window and the object's side; the
benchmark measures what the patterns cost, and the estimate for ``auto`` assumes the finer grid.
The default (64² × 128², 256 MiB of amplitudes) runs in a few minutes on two cores; ``--gib 2``
takes a few minutes per format and runner. ``--folder DIR --keep`` writes the files once under
``DIR`` and reuses them on the next run.
"""

import argparse
import io
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ENERGY_EV = 80e3
SEMIANGLE_MRAD = 30.0
DETECTOR_PIXEL_MRAD = 1.8975
STEP_A = 0.3
_MIB_HEADER_BYTES = 384
_ALLOWANCE_BYTES = 200e6  # the issue's fixed allowance, 200 MB
_FORMATS = ("npy", "mib", "hdf5")
_RUNNERS = ("cli", "worker")
_SCHEDULES = {
    "all": ({"A": 1, "B": 2, "C": 3, "final": 1}, True),
    "short": ({"A": 1, "B": 2, "C": 2, "final": 0}, False),
}
_SUFFIX = {"npy": ".npy", "mib": ".mib", "hdf5": ".h5"}
_POOL = 512  # distinct frames drawn; blocks pick from them (drawing 10⁹ counts would take long)
_BLOCK = 256


def _frames(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    """``n`` counted ``k × k`` patterns (uint16): a bright-field disc with a faint halo."""
    yy, xx = np.indices((k, k)) - k // 2
    radius_px = SEMIANGLE_MRAD / DETECTOR_PIXEL_MRAD
    mean = np.where(np.hypot(yy, xx) <= radius_px, 40.0, 0.05)
    return rng.poisson(mean, size=(n, k, k)).astype(np.uint16)


def _blocks(scan: int, k: int):
    """The scan's frames, 256 at a time (flat index order), each drawn from a pool."""
    rng = np.random.default_rng(0)
    pool = _frames(rng, _POOL, k)
    n = scan * scan
    for first in range(0, n, _BLOCK):
        yield pool[rng.integers(0, _POOL, size=min(_BLOCK, n - first))]


def _npy_header(scan: int, k: int) -> bytes:
    """The ``.npy`` (version 1.0) header of the ``(S, S, K, K)`` uint16 datacube."""
    out = io.BytesIO()
    header = {"descr": np.lib.format.dtype_to_descr(np.dtype(np.uint16)),
              "fortran_order": False, "shape": (scan, scan, k, k)}
    np.lib.format.write_array_header_1_0(out, header)
    return out.getvalue()


def _write_npy(path: Path, scan: int, k: int) -> None:
    with open(path, "wb") as fh:
        fh.write(_npy_header(scan, k))
        for block in _blocks(scan, k):
            fh.write(block.tobytes())


def _mib_header(number: int, k: int) -> bytes:
    head = (
        f"MQ1,{number:06d},{_MIB_HEADER_BYTES:05d},01,{k:04d},{k:04d},U16,   1x1,01,"
        "2024-03-01 10:00:00.000000,0.001000,0,0,0,1.200000E+1,5.110000E+2,0.000000E+0,"
        "0.000000E+0,0.000000E+0,0.000000E+0,0.000000E+0,0.000000E+0,3RX,MQ1A,"
        "2024-03-01T10:00:00.000000000Z,1000000ns,12,"
    ).encode("ascii")
    return head.ljust(_MIB_HEADER_BYTES, b"\x00")


def _write_mib(path: Path, scan: int, k: int) -> None:
    number = 1
    with open(path, "wb") as fh:
        for block in _blocks(scan, k):
            for frame in block.astype(">u2"):
                fh.write(_mib_header(number, k))
                fh.write(frame.tobytes())
                number += 1


def _write_hdf5(path: Path, scan: int, k: int) -> None:
    import h5py

    with h5py.File(path, "w") as f:
        data = f.create_dataset("datacube", shape=(scan * scan, k, k), dtype=np.uint16,
                                chunks=(16, k, k))
        first = 0
        for block in _blocks(scan, k):
            data[first : first + len(block)] = block
            first += len(block)


_WRITERS = {"npy": _write_npy, "mib": _write_mib, "hdf5": _write_hdf5}


def _file_bytes(fmt: str, scan: int, k: int) -> int | None:
    """The size a complete file of ``fmt`` has (none for HDF5, whose overhead varies)."""
    frames = scan * scan
    if fmt == "npy":
        return len(_npy_header(scan, k)) + frames * k * k * 2
    if fmt == "mib":
        return frames * (_MIB_HEADER_BYTES + k * k * 2)
    return None


def _data_file(fmt: str, folder: Path, scan: int, k: int) -> tuple[Path, bool]:
    """The file of ``fmt`` under ``folder``, written unless a complete one is there; whether it
    was reused."""
    path = folder / f"memory_{scan}x{scan}_{k}{_SUFFIX[fmt]}"
    want = _file_bytes(fmt, scan, k)
    done = path.with_name(path.name + ".done")  # written after the file is complete
    if path.exists() and done.exists() and (want is None or path.stat().st_size == want):
        return path, True
    done.unlink(missing_ok=True)
    _WRITERS[fmt](path, scan, k)
    done.touch()
    return path, False


def _config(fmt: str, scan: int, schedule: str) -> dict:
    data: dict = {"format": fmt}
    if fmt in ("mib", "hdf5"):
        data["scan_shape"] = [scan, scan]
    if fmt == "hdf5":
        data["dataset_path"] = "/datacube"
    stages, hpf = _SCHEDULES[schedule]
    return {
        "experiment": {
            "energy_eV": ENERGY_EV,
            "semiangle_mrad": SEMIANGLE_MRAD,
            "detector_pixel_mrad": DETECTOR_PIXEL_MRAD,
            "scan_step_A": STEP_A,
        },
        "data": data,
        "schedule": stages,
        "hpf": {"enabled": hpf},
        "engine": {"upsample": 1},
        "seed": 0,
    }


def _estimate_bytes(config: dict, scan: int, k: int) -> int:
    """The job's memory estimate (``icgd_core.memory``), as the worker checks it."""
    from icgd_core.config import ReconstructionConfig
    from icgd_core.memory import estimate_job_memory_bytes

    cfg = ReconstructionConfig.model_validate(config)
    return estimate_job_memory_bytes(cfg, (scan, scan), (k, k))


# A fresh parent per run, so that RUSAGE_CHILDREN holds this run's process tree alone.
_CLI_PARENT = (
    "import resource, subprocess, sys; "
    "rc = subprocess.call(sys.argv[1:]); "
    "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(rc)"
)
_WORKER_PARENT = """
import json, resource, signal, subprocess, sys, time
from pathlib import Path
from worker.store import JobStatus, open_store
url, storage, data, fmt, config = sys.argv[1:6]
store = open_store(url)
entry = {"name": Path(data).name, "size": Path(data).stat().st_size, "sha256": None,
         "path": data, "role": "data"}
dataset = store.create_dataset("bench", Path(data).stem, [entry])
store.update_dataset(dataset.id, "ready", info={"format": fmt})
job = store.create_job("bench", dataset.id, json.loads(Path(config).read_text()))
worker = subprocess.Popen([sys.executable, "-m", "worker", "--db", url, "--storage", storage,
                           "--slots", "1", "--poll-s", "0.2"], stderr=subprocess.DEVNULL)
while not store.get_job(job.id).status.terminal and worker.poll() is None:
    time.sleep(0.5)
worker.send_signal(signal.SIGTERM)
worker.wait()
done = store.get_job(job.id)
store.close()
if done.status is not JobStatus.SUCCEEDED:
    print(f"job {done.status}: {done.error}", file=sys.stderr)
print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
sys.exit(0 if done.status is JobStatus.SUCCEEDED else 1)
"""


def _run(runner: str, fmt: str, input_path: Path, config: dict, folder: Path):
    """Peak RSS (bytes) and wall seconds of one run's process tree, and its exit code."""
    cfg = folder / "config.json"
    cfg.write_text(json.dumps(config))
    work = folder / f"run-{runner}-{fmt}"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    if runner == "cli":
        cmd = [sys.executable, "-c", _CLI_PARENT, sys.executable, "-m", "icgd", "reconstruct",
               str(input_path), "--config", str(cfg), "--out", str(work / "result.zarr"),
               "--quiet"]
    elif runner == "worker":
        url = f"sqlite:///{(work / 'icgd.db').as_posix().lstrip('/')}"
        cmd = [sys.executable, "-c", _WORKER_PARENT, url, str(work), str(input_path), fmt,
               str(cfg)]
    else:
        raise ValueError(f"runner {runner!r}")
    started = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    seconds = time.perf_counter() - started
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr[-4000:])
    shutil.rmtree(work, ignore_errors=True)
    lines = proc.stdout.strip().splitlines()
    peak_kib = int(lines[-1]) if lines and lines[-1].isdigit() else 0
    return peak_kib * 1024, seconds, proc.returncode


def _scan_for(gib: float, k: int) -> int:
    """The largest square scan side whose uint16 ``k × k`` frames fit ``gib`` GiB."""
    return math.isqrt(int(gib * 2**30) // (2 * k * k))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scan", type=int, default=64, help="scan side S (positions)")
    parser.add_argument("--gib", type=float, default=None,
                        help="size of each uint16 file in GiB: sets S (overrides --scan)")
    parser.add_argument("--detector", type=int, default=128, help="detector side K (pixels)")
    parser.add_argument("--formats", nargs="+", default=list(_FORMATS), choices=_FORMATS)
    parser.add_argument("--runners", nargs="+", default=["cli"], choices=_RUNNERS)
    parser.add_argument("--schedule", default="all", choices=sorted(_SCHEDULES))
    parser.add_argument("--folder", type=Path, default=None, help="where to write the files")
    parser.add_argument("--keep", action="store_true",
                        help="keep the files in --folder and reuse complete ones")
    args = parser.parse_args()
    if args.keep and args.folder is None:
        parser.error("--keep needs --folder")
    k = args.detector
    scan = args.scan if args.gib is None else _scan_for(args.gib, k)
    amplitude_bytes = scan * scan * k * k * 4
    print(f"{scan}x{scan} scan, {k}^2 detector, uint16 counts; float32 amplitudes "
          f"{amplitude_bytes / 2**20:.0f} MiB; schedule {args.schedule}; bound 1.5 x "
          "amplitudes + 200 MB")
    print(f"{'format':<6} {'runner':<6} {'file MiB':>9} {'amp MiB':>8} {'est MiB':>8} "
          f"{'peak MiB':>9} {'ratio':>6} {'bound':>6} {'wall s':>7}")
    worst = 0.0
    with tempfile.TemporaryDirectory(dir=args.folder) as tmp:
        files = args.folder if args.keep else Path(tmp)
        for fmt in args.formats:
            path, _ = _data_file(fmt, files, scan, k)
            config = _config(fmt, scan, args.schedule)
            estimate = _estimate_bytes(config, scan, k)
            for runner in args.runners:
                peak, seconds, rc = _run(runner, fmt, path, config, Path(tmp))
                ratio = peak / (amplitude_bytes + _ALLOWANCE_BYTES)
                met = peak <= 1.5 * amplitude_bytes + _ALLOWANCE_BYTES
                worst = max(worst, ratio if rc == 0 else math.inf)
                status = "" if rc == 0 else f"  (exit {rc})"
                if peak > estimate:
                    status += "  (above the estimate)"
                print(f"{fmt:<6} {runner:<6} {os.path.getsize(path) / 2**20:>9.0f} "
                      f"{amplitude_bytes / 2**20:>8.0f} {estimate / 2**20:>8.0f} "
                      f"{peak / 2**20:>9.0f} {ratio:>6.2f} {'met' if met else 'missed':>6} "
                      f"{seconds:>7.1f}{status}", flush=True)
            if not args.keep:
                path.unlink()
                path.with_name(path.name + ".done").unlink()
    print(f"self_peak_rss_MiB={resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f}")
    print(f"peak_rss_over_data={worst:.3f}")


if __name__ == "__main__":
    main()
