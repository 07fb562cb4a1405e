"""Precision benchmark (paper Fig. 8): atom-column precision of ``none``, ``gd`` and ``icgd``
reconstructions of the shared multislice MoS2 dataset.

    python tests/benchmarks/bench_precision.py [--A 50 --B 650 --C 800 --final 50] [--margin 0.5]
        [--upsample 2]

Each mode reconstructs ``mos2_df0A_32x32_h_mixture.h5`` from the nominal raster; the precision
analysis runs on the final object phase inside the box of the final scan positions shrunk by
``--margin`` Å (the object is reconstructed poorly beyond the scan). Prints one row per mode:
residual RMS position error (after removing the mean translation, Å), columns analysed, the
Mo–S2 distance mean and std (pm; ideal a/√3 = 182.44 pm), the angle mean and std (degrees;
ideal 120°) and the RMS displacement from the fitted ideal lattice (pm).
"""

import argparse
import json
import sys
import time

from bench_accuracy import (
    MODES,
    SHARED,
    add_run_arguments,
    reconstruction_config,
    rms_error_A,
    schedule_of,
)

from icgd_core.analysis import PrecisionOptions, precision_analysis, weak_phase_rad
from icgd_core.config import example_config
from icgd_core.io import load_dataset
from icgd_core.workflow import reconstruct

DATASET = "mos2_df0A_32x32_h_mixture.h5"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_run_arguments(parser)
    parser.add_argument("--margin", type=float, default=0.5,
                        help="shrink the analysed box inside the scan by this much, Å")
    parser.add_argument("--modes", default=",".join(MODES), help="comma-separated modes")
    args = parser.parse_args(argv)
    path = SHARED / DATASET
    if not path.exists():
        print(f"{path} is not available", file=sys.stderr)
        return 1
    example = example_config()
    dataset = load_dataset(path, example.data, example.experiment)
    base = json.loads(example.model_dump_json())
    schedule = schedule_of(args)
    truth = dataset.positions_true_A
    nominal = rms_error_A(dataset.positions_nominal_A, truth)
    print(f"{DATASET} schedule {schedule} calibration={args.calibration} "
          f"upsample={args.upsample} margin={args.margin} Å nominal_A={nominal:.4f}")
    print(f"{'mode':<6} {'residual_A':>10} {'columns':>7} {'dist_mean_pm':>12} "
          f"{'dist_std_pm':>11} {'angle_mean':>10} {'angle_std':>9} {'disp_rms_pm':>11} "
          f"{'seconds':>8}")
    for mode in args.modes.split(","):
        started = time.perf_counter()
        config = reconstruction_config(base, mode, schedule, calibration=args.calibration,
                                       upsample=args.upsample)
        result = reconstruct(dataset, config)
        scan = result.positions_final_A
        options = PrecisionOptions(region_lo_A=tuple(scan.min(axis=0) + args.margin),
                                   region_hi_A=tuple(scan.max(axis=0) - args.margin))
        residual = rms_error_A(scan, truth)
        try:
            r = precision_analysis(weak_phase_rad(result.object), result.pixel_size_A,
                                   result.object_origin_A, options=options)
        except ValueError as error:
            print(f"{mode:<6} {residual:10.4f} analysis failed: {error}", flush=True)
            continue
        seconds = time.perf_counter() - started
        print(f"{mode:<6} {residual:10.4f} {r.n_columns:7d} {r.distance_mean_pm:12.2f} "
              f"{r.distance_std_pm:11.2f} {r.angle_mean_deg:10.2f} {r.angle_std_deg:9.2f} "
              f"{r.displacement_rms_pm:11.2f} {seconds:8.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
