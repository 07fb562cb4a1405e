"""``icgd simulate``: write a simulated 4D-STEM dataset with known scan-position errors.

The file has the layout of the shared multislice data (``datacube``, ``positions_nominal``,
``positions_true``, ``scan_index``, attributes with the error description) and loads with the
default config (``icgd config example`` holds the matching experiment).
"""

import argparse
import sys
from pathlib import Path

__all__ = ["register"]

# The values of icgd_core.simulate.ErrorCase, listed here so that the parser starts without the
# numerical core (a test checks that both lists agree).
CASES = ("none", "compress", "shear", "rotation", "flags_skips", "gaussian", "noise", "mixture")


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be ≥ 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "simulate",
        help="write a simulated dataset with known scan-position errors (HDF5)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--case", choices=CASES, required=True, help="which errors to apply")
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.h5", help="output file")
    parser.add_argument(
        "--scan", type=_positive_int, default=32, metavar="N", help="N × N scan (default 32)"
    )
    parser.add_argument(
        "--dose",
        type=_positive_float,
        default=None,
        metavar="E_PER_A2",
        help="dose in e/Å² with Poisson noise (default: noise-free)",
    )
    parser.add_argument(
        "--column-sigma",
        type=_positive_float,
        default=None,
        metavar="A",
        help="atom-column width σ in Å (default 0.4, smooth; 0.15 is like a real potential)",
    )
    parser.add_argument(
        "--oversample",
        type=_positive_int,
        default=1,
        metavar="U",
        help="sample exit waves U times finer and keep the detector's pixels, so scattering "
        "beyond its edge is lost as on a real detector (default 1; reconstruct with "
        "engine.upsample = U)",
    )
    parser.add_argument(
        "--defocus",
        type=float,
        default=0.0,
        metavar="A",
        help="probe defocus in Å, as experiment.defocus_A (C10 = −defocus; default 0, in focus)",
    )
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    parser.set_defaults(run=_run)


def _run(args) -> int:
    import numpy as np

    from icgd.cli import EXIT_OK, EXIT_USAGE
    from icgd_core.simulate import CrystalParams, ErrorCase, SimulationParams, simulate
    from icgd_core.simulate.writer import write_simulation_h5

    try:
        crystal = CrystalParams() if args.column_sigma is None else CrystalParams(
            column_sigma_A=args.column_sigma
        )
        params = SimulationParams(
            scan_shape=(args.scan, args.scan),
            dose_e_per_A2=args.dose,
            oversample=args.oversample,
            crystal=crystal,
            defocus_A=args.defocus,
        )
        sim = simulate(ErrorCase(args.case), params, np.random.default_rng(args.seed))
    except ValueError as exc:
        print(f"icgd simulate: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        path = write_simulation_h5(sim, args.out)
    except OSError as exc:
        print(f"icgd simulate: cannot write {args.out}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(
        f"{path}: {args.case}, {args.scan}×{args.scan} scan at {params.scan_step_A} Å, "
        f"{params.detector_px}×{params.detector_px} detector, "
        + ("in focus, " if params.defocus_A == 0 else f"{params.defocus_A:g} Å defocus, ")
        + ("noise-free" if args.dose is None else f"{args.dose:g} e/Å²")
        + f"; {sim.errors.description()}"
    )
    return EXIT_OK
