"""Benchmark of the ePIE + GD engine against the batched-FFT floor of the same work.

Run: ``python tests/benchmarks/bench_core.py [--repeats R]``. For each case (a 32×32 scan with
64² windows, a 64×64 scan with 128² windows, both at the 0.3 Å step and 1.8975 mrad detector
pixel of the bundled MoS2 data) it prints the seconds per iteration (ePIE object + probe update
+ GD position update), the floor (two FFTs per position with the same library, thread count,
batch shapes and entry point as the engine, :func:`icgd_core.fft.fft2_inplace`, timed in the
same run), their ratio and the peak RSS; beside it the floor through ``scipy.fft.fft2`` (whose
per-call dispatch the engine skips) and the ratio to that. The engine needs four FFTs per
position with the probe update (:mod:`icgd_core.engine._pass`), so 2 is the least ratio a
single thread can reach. The last lines are ``ratio_to_fft_floor=<worst ratio>`` and
``ratio_to_scipy_fft_floor=<worst ratio>``. ``--upsample U`` runs the same detector data on
the ``engine.upsample = U`` model (windows of ``U`` × the detector, floor of the same windows).

``--update simultaneous`` times the mini-batch update (``engine.update``) on the same cases
against the same floor (the sequential engine's batches on the CPU); ``--batch-size B`` sets
``engine.batch_size``. ``--device gpu`` runs it on CuPy (the floor stays the CPU's, so the
ratio is the speed-up's inverse; the device's own two-FFT floor at the simultaneous batch size
is printed beside it); without CuPy or a CUDA device it prints one line saying so and exits 0.
"""

import argparse
import resource
import statistics
import sys
import time

import numpy as np
import scipy.fft

from icgd_core.config import (
    Device,
    EngineConfig,
    ExperimentConfig,
    PositionsConfig,
    ReconstructionConfig,
    UpdateMode,
    check_geometry,
)
from icgd_core.engine import (
    HALO_PX,
    EngineState,
    EpiePlan,
    epie_iteration,
    gpu_unavailable_reason,
    initial_object,
    make_batches,
    object_grid,
    windows,
)
from icgd_core.fft import fft2_inplace
from icgd_core.physics import (
    Aberrations,
    detector_pixel_invA,
    make_probe,
    real_space_pixel_A,
    shift_ramps,
)
from icgd_core.simulate import CrystalParams, transmission

ENERGY_EV = 80e3
SEMIANGLE_MRAD = 30.0
DETECTOR_PIXEL_MRAD = 1.8975
STEP_A = 0.3
CASES = (("32x32 scan, 64^2 windows", 32, 64), ("64x64 scan, 128^2 windows", 64, 128))


def _dataset(scan: int, k: int, rng: np.random.Generator):
    """Noise-free patterns of a MoS2-like phase object at jittered raster positions."""
    pixel_A = real_space_pixel_A(k, detector_pixel_invA(ENERGY_EV, pixel_mrad=DETECTOR_PIXEL_MRAD))
    iy, ix = np.meshgrid(np.arange(scan), np.arange(scan), indexing="ij")
    positions = np.stack([iy.ravel(), ix.ravel()], axis=1) * STEP_A
    positions += rng.normal(0.0, 0.05, positions.shape)
    grid = object_grid(positions, pixel_A, k, margin_px=4)
    pix = np.stack(np.indices(grid.shape), axis=-1) * pixel_A + grid.origin_A
    obj = transmission(pix, CrystalParams()).astype(np.complex64)
    pixel_invA = detector_pixel_invA(ENERGY_EV, pixel_mrad=DETECTOR_PIXEL_MRAD)
    probe = make_probe(k, ENERGY_EV, SEMIANGLE_MRAD, pixel_invA, Aberrations())
    win = windows(positions, grid.origin_A, pixel_A, k)
    patterns = np.empty((positions.shape[0], k, k), np.float32)
    probe_hat = np.fft.fft2(probe)
    for start in range(0, positions.shape[0], 256):
        sl = slice(start, start + 256)
        shifted = np.fft.ifft2(probe_hat * shift_ramps(win.fractions[sl], k))
        patches = np.stack(
            [obj[y : y + k, x : x + k] for y, x in win.starts[sl]]
        )
        patterns[sl] = np.abs(np.fft.fft2(shifted * patches, norm="ortho")) ** 2
    state = EngineState(
        object=initial_object(grid.shape), probe=probe, positions_A=positions,
        object_origin_A=grid.origin_A, pixel_size_A=pixel_A,
    )
    return patterns, state


def _upsampled(state: EngineState, upsample: int) -> EngineState:
    """The start state on a grid ``upsample`` times finer (same Å, same Δk)."""
    if upsample == 1:
        return state
    k = state.window_px * upsample
    pixel_A = state.pixel_size_A / upsample
    grid = object_grid(state.positions_A, pixel_A, k, margin_px=4)
    pixel_invA = detector_pixel_invA(ENERGY_EV, pixel_mrad=DETECTOR_PIXEL_MRAD)
    probe = make_probe(k, ENERGY_EV, SEMIANGLE_MRAD, pixel_invA, Aberrations())
    return EngineState(object=initial_object(grid.shape), probe=probe,
                       positions_A=state.positions_A, object_origin_A=grid.origin_A,
                       pixel_size_A=pixel_A)


def _time_iteration(plan, state, seed: int) -> tuple[float, float]:
    """(wall, CPU) seconds of one pass with object, probe and GD position updates."""
    rng = np.random.default_rng(seed)
    wall, cpu = time.perf_counter(), time.process_time()
    epie_iteration(plan, state, rng=rng, update_object=True, update_probe=True,
                   position_step=PositionsConfig())
    return time.perf_counter() - wall, time.process_time() - cpu


def _time_floor(plan, state, seed: int, *, entry: str) -> tuple[float, float]:
    """(wall, CPU) seconds of two in-place orthonormal FFTs per position, batched as the
    engine batches them, through the engine's entry point (``engine``) or ``scipy.fft``."""
    k = plan.window_px
    starts = windows(state.positions_A, state.object_origin_A, state.pixel_size_A, k).starts
    batches = make_batches(starts, k + HALO_PX, np.random.default_rng(seed),
                           max_batch=plan.max_batch)
    buffer = (np.ones((max(b.size for b in batches), k, k)) * (1 + 1j)).astype(plan.complex_dtype)
    views = [buffer[0] if b.size == 1 else buffer[: b.size] for b in batches]
    workers = [plan.fft_workers(b.size) for b in batches]
    wall, cpu = time.perf_counter(), time.process_time()
    if entry == "engine":
        for view, w in zip(views, workers, strict=True):
            fft2_inplace(view, forward=True, workers=w)
            fft2_inplace(view, forward=False, workers=w)
    elif entry == "scipy":
        for view, w in zip(views, workers, strict=True):
            scipy.fft.fft2(view, norm="ortho", overwrite_x=True, workers=w)
            scipy.fft.ifft2(view, norm="ortho", overwrite_x=True, workers=w)
    else:
        raise ValueError(f"entry: unknown FFT entry point {entry!r}")
    return time.perf_counter() - wall, time.process_time() - cpu


def _time_device_floor(plan, repeats: int) -> float:
    """Median seconds of two orthonormal FFTs per position on the plan's device, in batches
    of the plan's simultaneous batch size (the device's own floor)."""
    arrays = plan.arrays
    k, n = plan.window_px, plan.n_positions
    size = min(n, plan.max_batch)
    buffer = arrays.to_device(np.ones((size, k, k), plan.complex_dtype), copy=True)
    times = []
    for _ in range(repeats + 1):  # the first is a warm-up (FFT plans)
        arrays.synchronize()
        wall = time.perf_counter()
        for first in range(0, n, size):
            view = buffer[: min(size, n - first)]
            view = arrays.fft2(view, forward=True)
            arrays.fft2(view, forward=False)
        arrays.synchronize()
        times.append(time.perf_counter() - wall)
    return statistics.median(times[1:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="timed iterations per case")
    parser.add_argument("--upsample", type=int, default=1, help="engine.upsample")
    parser.add_argument("--update", choices=[m.value for m in UpdateMode],
                        default=UpdateMode.SEQUENTIAL.value, help="engine.update")
    parser.add_argument("--device", choices=[d.value for d in Device], default=Device.CPU.value,
                        help="engine.device (gpu implies --update simultaneous)")
    parser.add_argument("--batch-size", type=int, default=None, help="engine.batch_size")
    args = parser.parse_args()
    device, update = Device(args.device), UpdateMode(args.update)
    if device is Device.GPU:
        reason = gpu_unavailable_reason()
        if reason is not None:
            print(f"--device gpu: no GPU engine here ({reason}); nothing timed")
            sys.exit(0)
        update = UpdateMode.SIMULTANEOUS
    worst = worst_scipy = 0.0
    for name, scan, k in CASES:
        patterns, state = _dataset(scan, k, np.random.default_rng(0))
        n = patterns.shape[0]
        engine = EngineConfig(upsample=args.upsample)
        experiment = ExperimentConfig(energy_eV=ENERGY_EV, semiangle_mrad=SEMIANGLE_MRAD,
                                      detector_pixel_mrad=DETECTOR_PIXEL_MRAD, scan_step_A=STEP_A)
        geometry = check_geometry(ReconstructionConfig(experiment=experiment, engine=engine),
                                  (k, k))
        floor_plan = EpiePlan(patterns, engine, geometry=geometry)  # the floor's batches
        plan = floor_plan
        if update is not UpdateMode.SEQUENTIAL or args.batch_size is not None:
            timed = engine.model_copy(update={"update": update, "device": device,
                                              "batch_size": args.batch_size})
            plan = EpiePlan(patterns, timed, geometry=geometry)
        state = _upsampled(state, args.upsample)
        del patterns
        _time_iteration(plan, state, 0)  # warm-up: buffers, FFT plans
        _time_floor(floor_plan, state, 0, entry="engine")
        _time_floor(floor_plan, state, 0, entry="scipy")
        iteration, floor, floor_scipy = [], [], []
        for r in range(args.repeats):  # interleaved, so all see the same machine load
            iteration.append(_time_iteration(plan, state, r))
            floor.append(_time_floor(floor_plan, state, r, entry="engine"))
            floor_scipy.append(_time_floor(floor_plan, state, r, entry="scipy"))
        t_it, cpu_it = (statistics.median(t) for t in zip(*iteration, strict=True))
        t_floor, cpu_floor = (statistics.median(t) for t in zip(*floor, strict=True))
        t_scipy = statistics.median(t for t, _ in floor_scipy)
        ratio, ratio_scipy = t_it / t_floor, t_it / t_scipy
        worst, worst_scipy = max(worst, ratio), max(worst_scipy, ratio_scipy)
        if update is not UpdateMode.SEQUENTIAL:
            print(f"{name}: update {update.value} on {plan.arrays.name}, batches of up to "
                  f"{min(n, plan.max_batch)} positions", end="")
            if device is Device.GPU:
                t_device = _time_device_floor(plan, args.repeats)
                print(f", device FFT floor {t_device:.4f} s, ratio {t_it / t_device:.2f}", end="")
            print()
        print(
            f"{name} (upsample {args.upsample}, windows {plan.window_px}^2): {n} positions, "
            f"{t_it:.3f} s/iteration ({t_it / n * 1e6:.1f} µs/position), "
            f"FFT floor {t_floor:.3f} s ({t_floor / n * 1e6:.1f} µs/position), ratio {ratio:.2f}; "
            f"CPU time {cpu_it:.3f} s vs {cpu_floor:.3f} s, ratio {cpu_it / cpu_floor:.2f}; "
            f"the engine runs 4 FFTs per position, so {ratio / 2:.2f} × its own FFT time; "
            f"scipy.fft floor {t_scipy:.3f} s, ratio {ratio_scipy:.2f}; "
            f"FFT workers {plan.workers}"
        )
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {peak_mib:.0f} MiB (the 4096 × 128² float32 patterns alone are 256 MiB)")
    print(f"ratio_to_fft_floor={worst:.2f}")
    print(f"ratio_to_scipy_fft_floor={worst_scipy:.2f}")


if __name__ == "__main__":
    main()
