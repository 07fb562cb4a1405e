"""Peak memory of ``icgd reconstruct`` against the float32 amplitudes it must hold.

Run: ``python tests/benchmarks/bench_memory.py [--scan S] [--detector K] [--formats ...]``.
Writes counted (Poisson, uint16) patterns of a bright-field disc on a ``S × S`` scan with a
``K × K`` detector as ``.npy``, Merlin ``.mib`` and HDF5 (the benchmark writes each itself, in
blocks), runs ``icgd reconstruct`` on each in a subprocess for a short schedule (calibration
on, every stage once) and reads the subprocess's peak RSS (``VmHWM`` by ``getrusage``). Per
format it prints the amplitude bytes (``S² K² × 4``), the peak RSS, the ratio
``peak / (amplitudes + 200 MB)`` and whether the peak is within the target ``1.5 ×
amplitudes + 200 MB``; the last line is ``peak_rss_over_data=<worst ratio>``. The default
(64² × 128², 256 MiB of amplitudes) runs in a few minutes on two cores.
"""

import argparse
import json
import os
import resource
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
_ALLOWANCE_BYTES = 200e6  # the fixed allowance, 200 MB
_FORMATS = ("npy", "mib", "hdf5")


def _frames(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    """``n`` counted ``k × k`` patterns (uint16): a bright-field disc with a faint halo."""
    yy, xx = np.indices((k, k)) - k // 2
    radius_px = SEMIANGLE_MRAD / DETECTOR_PIXEL_MRAD
    mean = np.where(np.hypot(yy, xx) <= radius_px, 40.0, 0.05)
    return rng.poisson(mean, size=(n, k, k)).astype(np.uint16)


def _blocks(rng: np.random.Generator, scan: int, k: int):
    """The scan's frames, 256 at a time (flat index order)."""
    n = scan * scan
    for first in range(0, n, 256):
        yield _frames(rng, min(256, n - first), k)


def _write_npy(path: Path, scan: int, k: int, rng: np.random.Generator) -> None:
    out = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint16, shape=(scan, scan, k, k))
    flat = out.reshape(-1, k, k)
    first = 0
    for block in _blocks(rng, scan, k):
        flat[first : first + len(block)] = block
        first += len(block)
    out.flush()
    del out, flat


def _mib_header(number: int, k: int) -> bytes:
    head = (
        f"MQ1,{number:06d},{_MIB_HEADER_BYTES:05d},01,{k:04d},{k:04d},U16,   1x1,01,"
        "2024-03-01 10:00:00.000000,0.001000,0,0,0,1.200000E+1,5.110000E+2,0.000000E+0,"
        "0.000000E+0,0.000000E+0,0.000000E+0,0.000000E+0,0.000000E+0,3RX,MQ1A,"
        "2024-03-01T10:00:00.000000000Z,1000000ns,12,"
    ).encode("ascii")
    return head.ljust(_MIB_HEADER_BYTES, b"\x00")


def _write_mib(path: Path, scan: int, k: int, rng: np.random.Generator) -> None:
    number = 1
    with open(path, "wb") as fh:
        for block in _blocks(rng, scan, k):
            for frame in block.astype(">u2"):
                fh.write(_mib_header(number, k))
                fh.write(frame.tobytes())
                number += 1


def _write_hdf5(path: Path, scan: int, k: int, rng: np.random.Generator) -> None:
    import h5py

    with h5py.File(path, "w") as f:
        data = f.create_dataset("datacube", shape=(scan * scan, k, k), dtype=np.uint16,
                                chunks=(16, k, k))
        first = 0
        for block in _blocks(rng, scan, k):
            data[first : first + len(block)] = block
            first += len(block)


def _config(fmt: str, scan: int) -> dict:
    data: dict = {"format": fmt}
    if fmt in ("mib", "hdf5"):
        data["scan_shape"] = [scan, scan]
    if fmt == "hdf5":
        data["dataset_path"] = "/datacube"
    return {
        "experiment": {
            "energy_eV": ENERGY_EV,
            "semiangle_mrad": SEMIANGLE_MRAD,
            "detector_pixel_mrad": DETECTOR_PIXEL_MRAD,
            "scan_step_A": STEP_A,
        },
        "data": data,
        "schedule": {"A": 1, "B": 2, "C": 3, "final": 1},
        "engine": {"upsample": 1},
        "seed": 0,
    }


def _run(input_path: Path, config: dict, folder: Path) -> tuple[int, float, int]:
    """Peak RSS (bytes) and wall seconds of one ``icgd reconstruct`` subprocess, and its rc."""
    cfg = folder / "config.json"
    cfg.write_text(json.dumps(config))
    out = folder / "result.zarr"
    code = (
        "import resource, subprocess, sys; "
        "rc = subprocess.call(sys.argv[1:]); "
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(rc)"
    )
    cmd = [sys.executable, "-m", "icgd", "reconstruct", str(input_path), "--config", str(cfg),
           "--out", str(out), "--quiet"]
    started = time.perf_counter()
    # A fresh parent per run, so RUSAGE_CHILDREN holds this run's peak alone.
    proc = subprocess.run([sys.executable, "-c", code, *cmd], capture_output=True, text=True)
    seconds = time.perf_counter() - started
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr)
    peak_kib = int(proc.stdout.strip().splitlines()[-1])
    return peak_kib * 1024, seconds, proc.returncode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scan", type=int, default=64, help="scan side S (positions)")
    parser.add_argument("--detector", type=int, default=128, help="detector side K (pixels)")
    parser.add_argument("--formats", nargs="+", default=list(_FORMATS), choices=_FORMATS)
    parser.add_argument("--folder", type=Path, default=None, help="where to write the files")
    args = parser.parse_args()
    scan, k = args.scan, args.detector
    amplitude_bytes = scan * scan * k * k * 4
    writers = {"npy": (_write_npy, ".npy"), "mib": (_write_mib, ".mib"),
               "hdf5": (_write_hdf5, ".h5")}
    print(f"{scan}x{scan} scan, {k}^2 detector, uint16 counts; float32 amplitudes "
          f"{amplitude_bytes / 2**20:.0f} MiB; bound 1.5 x amplitudes + 200 MB")
    print(f"{'format':<6} {'file MiB':>9} {'amp MiB':>8} {'peak MiB':>9} {'ratio':>6} "
          f"{'bound':>6} {'wall s':>7}")
    worst = 0.0
    with tempfile.TemporaryDirectory(dir=args.folder) as tmp:
        folder = Path(tmp)
        for fmt in args.formats:
            write, suffix = writers[fmt]
            path = folder / f"data{suffix}"
            write(path, scan, k, np.random.default_rng(0))
            peak, seconds, rc = _run(path, _config(fmt, scan), folder)
            ratio = peak / (amplitude_bytes + _ALLOWANCE_BYTES)
            within = "met" if peak <= 1.5 * amplitude_bytes + _ALLOWANCE_BYTES else "missed"
            worst = max(worst, ratio)
            status = "" if rc == 0 else f"  (exit {rc})"
            print(f"{fmt:<6} {os.path.getsize(path) / 2**20:>9.0f} {amplitude_bytes / 2**20:>8.0f} "
                  f"{peak / 2**20:>9.0f} {ratio:>6.2f} {within:>6} {seconds:>7.1f}{status}",
                  flush=True)
            path.unlink()
    print(f"self_peak_rss_MiB={resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f}")
    print(f"peak_rss_over_data={worst:.3f}")


if __name__ == "__main__":
    main()
