"""Accuracy benchmark: ``none``, ``gd`` and ``icgd`` on every simulated error class and on the
shared multislice MoS2 datasets, with long schedules.

    python tests/benchmarks/bench_accuracy.py [--scan 32] [--A 50 --B 650 --C 800 --final 50]
        [--dose 1e6] [--column-sigma 0.15 --oversample 2] [--upsample 2]

``--dose`` adds Poisson-noise rows (``none`` and ``mixture`` at that dose, e/Å²) to the
noise-free ones. ``--column-sigma`` and ``--oversample`` set the simulated specimen's column
width (Å) and how much finer its exit waves are sampled than the detector defines (scattering
beyond the detector is lost); ``--upsample`` is ``engine.upsample`` of every run.

Prints one row per (case, mode): nominal RMS error, residual RMS error (both after removing the
mean translation, Å), iterations and seconds; the last line is
``worst_icgd_over_nominal=<x> min_gd_over_icgd=<y>``.
"""

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from icgd_core.config import NoiseModel, ReconstructionConfig, example_config
from icgd_core.io import load_dataset
from icgd_core.simulate import CrystalParams, ErrorCase, SimulationParams, simulate
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import reconstruct

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data"
MODES = ("none", "gd", "icgd")


def rms_error_A(positions_A: np.ndarray, truth_A: np.ndarray) -> float:
    """RMS distance after removing the mean translation, Å."""
    error = positions_A - truth_A
    error = error - error.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


def reconstruction_config(base: dict, mode: str, schedule: dict, *, calibration: bool = False,
                          low_frequencies: str = "stage3",
                          noise_model: str = NoiseModel.AUTO.value,
                          upsample: int = 1) -> ReconstructionConfig:
    """``base`` (a config as JSON data) run in ``mode`` with ``schedule``; line pieces grow four
    times over stage 2."""
    data = json.loads(json.dumps(base))
    data["engine"]["noise_model"] = noise_model
    data["engine"]["upsample"] = upsample
    data["hpf"]["low_frequencies"] = low_frequencies
    data["mode"] = mode
    data["schedule"] = schedule
    data["calibration"]["enabled"] = calibration
    data["line"]["pieces_every"] = max(1, (schedule["B"] - schedule["A"]) // 4)
    return ReconstructionConfig.model_validate(data)


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The schedule (paper defaults), ``--calibration`` and ``--upsample`` of every benchmark."""
    parser.add_argument("--A", type=int, default=50)
    parser.add_argument("--B", type=int, default=650)
    parser.add_argument("--C", type=int, default=800)
    parser.add_argument("--final", type=int, default=50)
    parser.add_argument("--calibration", action="store_true", help="run stage 0 as well")
    parser.add_argument("--upsample", type=int, default=1, help="engine.upsample of every run")


def schedule_of(args: argparse.Namespace) -> dict:
    """The schedule section from :func:`add_run_arguments`' options."""
    return {"A": args.A, "B": args.B, "C": args.C, "final": args.final}


def _cases(scan: int, detector_px: int, doses: tuple[float, ...], *,
           column_sigma_A: float | None, oversample: int):
    crystal = CrystalParams() if column_sigma_A is None else CrystalParams(
        column_sigma_A=column_sigma_A
    )
    params = SimulationParams(
        scan_shape=(scan, scan),
        detector_px=detector_px,
        detector_pixel_mrad=1.8975 * 64 / detector_px,
        oversample=oversample,
        crystal=crystal,
    )
    runs = [(case, None) for case in ErrorCase]
    runs += [(case, dose) for dose in doses for case in (ErrorCase.NONE, ErrorCase.MIXTURE)]
    for case, dose in runs:
        sim = simulate(case, dataclasses.replace(params, dose_e_per_A2=dose),
                       np.random.default_rng(7))
        base = json.loads(sim.to_config().model_dump_json())
        name = case.value if dose is None else f"{case.value}_dose{dose:.0e}".replace("e+0", "e")
        yield name, dataset_from_simulation(sim), base
    example = example_config()
    for name in ("mos2_df0A_32x32_h_mixture.h5", "mos2_df0A_32x32_h_mixture_dose1e5.h5"):
        path = SHARED / name
        if path.exists():
            dataset = load_dataset(path, example.data, example.experiment)
            yield path.stem, dataset, json.loads(example.model_dump_json())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scan", type=int, default=32)
    parser.add_argument("--detector", type=int, default=64)
    add_run_arguments(parser)
    parser.add_argument("--only", default=None, help="comma-separated case names")
    parser.add_argument("--low-frequencies", default="stage3", choices=("stage2", "stage3"),
                        help="hpf.low_frequencies of the iCGD runs")
    parser.add_argument("--noise-model", default=NoiseModel.AUTO.value,
                        choices=[m.value for m in NoiseModel],
                        help="engine.noise_model of every run (default: the config's)")
    parser.add_argument("--dose", type=float, action="append", default=[],
                        help="also run none and mixture with Poisson noise at this dose, e/Å²")
    parser.add_argument("--column-sigma", type=float, default=None,
                        help="simulated column width σ, Å (default: the simulator's)")
    parser.add_argument("--oversample", type=int, default=1,
                        help="simulated exit waves this many times finer than the detector")
    args = parser.parse_args(argv)
    schedule = schedule_of(args)
    print(f"schedule {schedule} calibration={args.calibration} "
          f"low_frequencies={args.low_frequencies} noise_model={args.noise_model} "
          f"column_sigma={args.column_sigma} oversample={args.oversample} "
          f"upsample={args.upsample}")
    print(f"{'case':<40} {'nominal_A':>9} " + " ".join(f"{m + '_A':>9}" for m in MODES)
          + f" {'iters':>6} {'seconds':>8}")
    worst_icgd_over_nominal = 0.0
    min_gd_over_icgd = float("inf")
    for name, dataset, base in _cases(args.scan, args.detector, tuple(args.dose),
                                      column_sigma_A=args.column_sigma,
                                      oversample=args.oversample):
        if args.only and name not in args.only.split(","):
            continue
        truth = dataset.positions_true_A
        nominal = rms_error_A(dataset.positions_nominal_A, truth)
        residual = {}
        started = time.perf_counter()
        for mode in MODES:
            config = reconstruction_config(base, mode, schedule, calibration=args.calibration,
                                           low_frequencies=args.low_frequencies,
                                           noise_model=args.noise_model,
                                           upsample=args.upsample)
            result = reconstruct(dataset, config)
            residual[mode] = rms_error_A(result.positions_final_A, truth)
        seconds = time.perf_counter() - started
        print(f"{name:<40} {nominal:9.4f} " + " ".join(f"{residual[m]:9.4f}" for m in MODES)
              + f" {len(result.error):6d} {seconds:8.1f}", flush=True)
        if nominal > 0:
            worst_icgd_over_nominal = max(worst_icgd_over_nominal, residual["icgd"] / nominal)
            min_gd_over_icgd = min(min_gd_over_icgd, residual["gd"] / residual["icgd"])
    print(f"worst_icgd_over_nominal={worst_icgd_over_nominal:.3f} "
          f"min_gd_over_icgd={min_gd_over_icgd:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
