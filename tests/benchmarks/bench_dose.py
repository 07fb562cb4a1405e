"""Dose benchmark: ``none``, ``gd`` and ``icgd`` with the default config against the Cramér–Rao
bound of the scan positions, at several doses and defoci (issue #11).

    python tests/benchmarks/bench_dose.py [--A 10 --B 60 --C 80 --final 10] [--quick]
        [--only NAME[,NAME...]] [--truth-iterations 60] [--upsample auto|1|2]

Rows: the shared multislice mixture (``shared_df0`` noise-free, ``shared_df0_dose1e6``,
``_dose1e5``, ``_dose1e4``; ``shared_df150`` noise-free at 150 Å defocus, and its Poisson
samples ``shared_df150_dose1e6`` / ``_dose1e5`` drawn here with a fixed seed) and the simulator's
mixture of sharp columns (σ 0.15 Å, exit waves twice as fine as the detector) at the same doses
and at 0, 100 and 200 Å defocus (``sim_df<defocus>[_dose<dose>]``). ``--quick``: simulator rows
only, a 16 × 16 scan and a tiny schedule. Every run uses the default config (calibration on),
only the experiment (from the file's attributes or ``Simulation.to_config``) and the schedule
set (``--upsample`` fixes ``engine.upsample`` instead of its default ``auto``, for comparison).
A mode the dose premise refuses (``positions.min_counts_per_position``) is shown as
``refused``.

The bound (:mod:`icgd_core.analysis.fisher`) is that of positions estimated with the object and
probe known, at the true positions: for simulator rows the simulator's own specimen
(``transmission`` of its crystal) on its exit-wave grid, ``oversample`` times finer than the
detector, with its probe (window ``oversample × K``, the detector its central ``K × K``
frequencies); for the shared files, which carry no truth object, the object and probe of a
noise-free reconstruction (mode ``none``, ``--truth-iterations`` iterations) at the true
positions, with counts scaled to the measured mean pattern sum. Noise-free rows have no bound.

Columns: nominal and per-mode residual RMS position error (after removing the mean
translation, Å), the bound on it ``sqrt(mean trace F⁻¹)`` (Å), the van Trees bound of the jitter
alone with its true spread as the prior (``bayes_A``: no estimator's residual is below it on
average, since no constraint pools an independent per-position error), the bounds on the scan
rotation (°) and isotropic scale (%), residual ÷ bound for ``gd`` and ``icgd``, the
calibration's decision (its rotation and scale error against the least-squares affine of the
true positions when applied) and the RMS error of the calibrated start positions, seconds, and
the ``engine.upsample`` factor the runs used (``a1``/``a2``: chosen by ``auto``). The last line is
``worst_default_residual_A_at_1e5=<largest icgd residual at 1e5 e/Å²>
icgd_over_gd_at_1e5=<largest icgd/gd ratio there> calibration_never_worse=<yes: no calibrated
start is farther from the truth than the nominal raster>``.
"""

import argparse
import dataclasses
import json
import math
import sys
import time

import h5py
import numpy as np
from bench_accuracy import MODES, SHARED, rms_error_A, schedule_of

from icgd_core.analysis import expected_counts, scan_bound
from icgd_core.calibration.decompose import fit_affine_parameters
from icgd_core.config import (
    CalibrationConfig,
    ConfigError,
    DataConfig,
    ExperimentConfig,
    ReconstructionConfig,
    ScheduleConfig,
)
from icgd_core.io import load_dataset
from icgd_core.physics import Aberrations, make_probe
from icgd_core.simulate import CrystalParams, ErrorCase, SimulationParams, simulate, transmission
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import reconstruct

DOSES = (None, 1e6, 1e5, 1e4)
DEFOCI_A = (0.0, 100.0, 200.0)
SHARED_FILES = (
    ("shared_df0", "mos2_df0A_32x32_h_mixture.h5", None),
    ("shared_df0_dose1e6", "mos2_df0A_32x32_h_mixture_dose1e6.h5", 1e6),
    ("shared_df0_dose1e5", "mos2_df0A_32x32_h_mixture_dose1e5.h5", 1e5),
    ("shared_df0_dose1e4", "mos2_df0A_32x32_h_mixture_dose1e4.h5", 1e4),
    ("shared_df150", "mos2_df150A_32x32_h_mixture.h5", None),
)
SAMPLED_DOSES = (1e6, 1e5)
"""Doses of the Poisson samples drawn here from the noise-free 150 Å file (``SAMPLE_SEED``)."""
SAMPLE_SEED = 20261225
NOISE_FREE_REFERENCE = {0.0: "mos2_df0A_32x32_h_mixture.h5",
                        150.0: "mos2_df150A_32x32_h_mixture.h5"}


def _dose_tag(dose: float | None) -> str:
    return "" if dose is None else f"_dose{dose:.0e}".replace("e+0", "e")


def _default_config(experiment: ExperimentConfig, schedule: dict) -> ReconstructionConfig:
    """The default config: only the experiment and the schedule set."""
    return ReconstructionConfig(experiment=experiment, schedule=ScheduleConfig(**schedule))


def _affine_of(nominal_A: np.ndarray, true_A: np.ndarray) -> np.ndarray:
    """Least-squares ``M`` of ``true − mean = (nominal − mean) @ M`` (row vectors)."""
    s = nominal_A - nominal_A.mean(axis=0)
    r = true_A - true_A.mean(axis=0)
    return np.linalg.lstsq(s, r, rcond=None)[0]


def _sim_truth(sim) -> dict:
    """The simulator's specimen and probe on its exit-wave grid (``oversample`` × finer)."""
    p = sim.params
    os_ = p.oversample
    k_wide = p.detector_px * os_
    pixel = sim.pixel_size_A / os_
    electrons = p.electrons_per_position or 1.0
    probe = make_probe(k_wide, p.energy_eV, p.semiangle_mrad, p.pixel_invA,
                       Aberrations(C10_A=-p.defocus_A), total_intensity=electrons)
    lo = sim.positions_true_A.min(axis=0) - (k_wide // 2 + 4) * pixel
    hi = sim.positions_true_A.max(axis=0) + (k_wide // 2 + 4) * pixel
    shape = np.ceil((hi - lo) / pixel).astype(int) + 1
    iy, ix = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    obj = transmission(np.stack([iy, ix], axis=-1) * pixel + lo, p.crystal)
    return {"object": obj, "probe": probe, "origin_A": lo, "pixel_A": pixel, "dose_scale": 1.0,
            "detector_px": p.detector_px,
            "source": f"simulator specimen on its {os_}x exit-wave grid"}


def _sim_rows(scan: int, schedule: dict):
    for defocus in DEFOCI_A:
        for dose in DOSES:
            params = SimulationParams(
                scan_shape=(scan, scan), crystal=CrystalParams(column_sigma_A=0.15),
                oversample=2, dose_e_per_A2=dose, defocus_A=defocus)
            name = f"sim_df{defocus:.0f}{_dose_tag(dose)}"
            yield name, dose, defocus, lambda params=params: _sim_row(params, schedule)


def _sim_row(params: SimulationParams, schedule: dict):
    sim = simulate(ErrorCase.MIXTURE, params, np.random.default_rng(7))
    config = _default_config(sim.to_config().experiment, schedule)
    truth = None
    if params.dose_e_per_A2 is not None:
        truth = dict(_sim_truth(sim), jitter_sigma_A=params.errors.jitter_sigma_A)
    return dataset_from_simulation(sim), config, truth


def _experiment_of(path) -> ExperimentConfig:
    with h5py.File(path, "r") as f:
        a = f.attrs
        return ExperimentConfig(
            energy_eV=float(a["energy_eV"]), semiangle_mrad=float(a["semiangle_mrad"]),
            defocus_A=float(a["defocus_A"]),
            detector_pixel_mrad=float(a["detector_pixel_size_mrad"]),
            scan_step_A=float(a["scan_step_A"]))


def _shared_truth(defocus_A: float, iterations: int, cache: dict) -> dict:
    """Object and probe of a noise-free reconstruction (mode none) at the true positions."""
    if defocus_A not in cache:
        path = SHARED / NOISE_FREE_REFERENCE[defocus_A]
        experiment = _experiment_of(path)
        dataset = load_dataset(path, DataConfig(), experiment)
        at_truth = dataclasses.replace(dataset, positions_nominal_A=dataset.positions_true_A)
        config = ReconstructionConfig(
            experiment=experiment, calibration=CalibrationConfig(enabled=False),
            schedule=ScheduleConfig(A=iterations, B=iterations, C=iterations, final=0),
            mode="none")
        result = reconstruct(at_truth, config)
        cache[defocus_A] = {
            "object": result.object, "probe": result.probe, "origin_A": result.object_origin_A,
            # an upsampled reconstruction (auto) measures only the detector's frequencies
            "pixel_A": result.pixel_size_A, "detector_px": int(dataset.patterns.shape[-1]),
            "source": f"noise-free reconstruction of {path.name} at the true positions "
                      f"({iterations} it., error {result.error[-1]:.2e})"}
    return cache[defocus_A]


def _poisson_sample(dataset, dose: float, step_A: float):
    """The noise-free file's patterns (fractions of the incident probe) counted at ``dose``
    e/Å²: Poisson with mean ``dose · step²`` electrons per incident probe (a fixed seed)."""
    electrons = dose * step_A**2
    counts = np.random.default_rng(SAMPLE_SEED).poisson(
        np.asarray(dataset.patterns, dtype=np.float64) * electrons).astype(np.float32)
    counts.flags.writeable = False
    return dataclasses.replace(dataset, patterns=counts)


def _shared_row(path, dose, schedule, iterations, cache, *, sampled: bool = False):
    experiment = _experiment_of(path)
    dataset = load_dataset(path, DataConfig(), experiment)
    if sampled:
        dataset = _poisson_sample(dataset, dose, experiment.scan_step_A)
    config = _default_config(experiment, schedule)
    truth = None
    if dose is not None:
        ref = _shared_truth(experiment.defocus_A, iterations, cache)
        model = expected_counts(ref["object"], ref["probe"], dataset.positions_true_A,
                                ref["origin_A"], ref["pixel_A"], detector_px=ref["detector_px"])
        # Counted file: the measured pattern sums give the counts per unit |Ψ|².
        scale = float(np.mean(np.sum(dataset.patterns, axis=(1, 2), dtype=np.float64))
                      / np.mean(np.sum(model, axis=(1, 2))))
        with h5py.File(path, "r") as f:
            jitter = float(json.loads(f.attrs["error_params_json"])["noise_sigma_A"])
        truth = dict(ref, dose_scale=scale, jitter_sigma_A=jitter)
    return dataset, config, truth


def _shared_rows(schedule: dict, iterations: int):
    cache: dict = {}
    for name, file_name, dose in SHARED_FILES:
        path = SHARED / file_name
        if not path.exists():
            continue
        with h5py.File(path, "r") as f:
            defocus = float(f.attrs["defocus_A"])
        yield name, dose, defocus, (lambda path=path, dose=dose:
                                    _shared_row(path, dose, schedule, iterations, cache))
    # No counted file exists at 150 Å: Poisson samples of the noise-free one stand in.
    path = SHARED / NOISE_FREE_REFERENCE[150.0]
    if path.exists():
        for dose in SAMPLED_DOSES:
            yield (f"shared_df150{_dose_tag(dose)}", dose, 150.0,
                   lambda dose=dose: _shared_row(path, dose, schedule, iterations, cache,
                                                 sampled=True))


def _calibration_summary(record: dict | None, true_matrix: np.ndarray) -> str:
    if record is None:
        return "off"
    if not record.get("applied"):
        return "declined"
    try:
        cal = fit_affine_parameters(np.asarray(record["matrix"]))
        true = fit_affine_parameters(true_matrix)
    except ValueError as error:  # a mirror (transposed detector) has no decomposition
        return f"applied ({error})"
    rot = cal.rotation_deg - true.rotation_deg
    scale = 100.0 * (cal.scale / true.scale - 1.0)
    return f"applied rot{rot:+.2f}° scale{scale:+.1f}%"


def _jitter_bayes_bound_A(fisher: np.ndarray, jitter_sigma_A: float) -> float:
    """The van Trees bound of the jitter alone: ``sqrt(mean trace (F + I/σ²)⁻¹)`` (Å).

    The jitter is independent between positions, normal with ``σ`` per axis: no constraint can
    pool it, and no estimator, whatever prior it uses, has a smaller mean squared error on it.
    The pooled classes (affine, lines, smooth) add to any residual, so a residual below this
    is not possible on average; a target below it cannot be met on that data.
    """
    prior = np.eye(2) / max(jitter_sigma_A, 1e-12) ** 2
    return float(np.sqrt(np.mean(np.trace(np.linalg.inv(fisher + prior), axis1=1, axis2=2))))


def _fmt(value: float | None, width: int, digits: int) -> str:
    if value is None or not math.isfinite(value):
        return f"{'-':>{width}}"
    return f"{value:{width}.{digits}f}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--A", type=int, default=None, help="end of stage 1 (default 10)")
    parser.add_argument("--B", type=int, default=None, help="end of stage 2 (default 60)")
    parser.add_argument("--C", type=int, default=None, help="end of stage 3 (default 80)")
    parser.add_argument("--final", type=int, default=None, help="stage 4 (default 10)")
    parser.add_argument("--quick", action="store_true",
                        help="simulator rows only, 16 × 16 scan, tiny schedule (3/13/18/3)")
    parser.add_argument("--only", default=None, help="comma-separated row names")
    parser.add_argument("--upsample", default="auto",
                        help="engine.upsample of every run (default: the config's auto)")
    parser.add_argument("--truth-iterations", type=int, default=60,
                        help="iterations of the noise-free reconstructions at the true "
                             "positions that stand in for the shared files' truth")
    args = parser.parse_args(argv)
    short = (3, 13, 18, 3) if args.quick else (10, 60, 80, 10)
    for key, default in zip(("A", "B", "C", "final"), short, strict=True):
        if getattr(args, key) is None:
            setattr(args, key, default)
    schedule = schedule_of(args)
    rows = list(_sim_rows(16 if args.quick else 32, schedule))
    if not args.quick:
        rows = list(_shared_rows(schedule, args.truth_iterations)) + rows
    if args.only:
        wanted = set(args.only.split(","))
        unknown = wanted - {r[0] for r in rows}
        if unknown:
            print(f"--only: unknown rows {sorted(unknown)}; known: {[r[0] for r in rows]}",
                  file=sys.stderr)
            return 2
        rows = [r for r in rows if r[0] in wanted]
    print(f"schedule {schedule}, default config otherwise (calibration on); "
          f"{'quick: 16x16 simulator scans' if args.quick else 'full'}")
    header = (f"{'dataset':<20} {'dose':>6} {'df_A':>5} {'nominal':>7} "
              + " ".join(f"{m:>7}" for m in MODES)
              + f" {'crb_A':>7} {'bayes_A':>7} {'rot_deg':>7} {'scl_%':>6}"
              + f" {'gd/crb':>6} {'icgd/crb':>8}"
              + f" {'cal_start':>9} {'seconds':>7} {'up':>3}  calibration")
    print(header)
    sources: dict[str, str] = {}
    reasons: list[str] = []
    refusals: list[str] = []
    at_1e5: list[tuple[float, float]] = []
    never_worse = True
    for name, dose, defocus, build in rows:
        started = time.perf_counter()
        dataset, config, truth = build()
        true = dataset.positions_true_A
        nominal = rms_error_A(dataset.positions_nominal_A, true)
        residual, records = {}, {}
        engine = {**config.engine.model_dump(), "upsample": args.upsample}
        for mode in MODES:
            try:
                result = reconstruct(dataset, ReconstructionConfig.model_validate(
                    {**config.model_dump(), "mode": mode, "engine": engine}))
            except ConfigError as refused:  # the dose premise: positions are not refined
                residual[mode] = math.nan
                refusals.append(f"{name} {mode}: {str(refused)[:100]}...")
                continue
            residual[mode] = rms_error_A(result.positions_final_A, true)
            records[mode] = result
        icgd = records.get("icgd", records["none"])
        chosen = icgd.upsample or {}
        factor = f"{'a' if chosen.get('rule') == 'auto' else ''}{chosen.get('factor', '?')}"
        cal_start = rms_error_A(icgd.positions_calibrated_A, true)
        never_worse &= cal_start <= nominal + 1e-9
        crb = rot = scl = bayes = None
        if truth is not None:
            bound = scan_bound(truth["object"], truth["probe"], true, dataset.positions_nominal_A,
                               truth["origin_A"], truth["pixel_A"],
                               dose_scale=truth["dose_scale"], detector_px=truth["detector_px"],
                               matrix=_affine_of(dataset.positions_nominal_A, true))
            crb, rot, scl = bound.rms_A, bound.affine.rotation_deg, bound.affine.scale_percent
            bayes = _jitter_bayes_bound_A(bound.fisher, truth["jitter_sigma_A"])
            sources[name] = truth["source"]
        calibration = _calibration_summary(icgd.calibration,
                                           _affine_of(dataset.positions_nominal_A, true))
        if icgd.calibration is not None and not icgd.calibration.get("applied"):
            reasons.append(f"{name}: {icgd.calibration.get('reason')}")
        seconds = time.perf_counter() - started
        ratio = {m: (residual[m] / crb if crb else None) for m in ("gd", "icgd")}
        dose_text = "-" if dose is None else f"{dose:.0e}".replace("e+0", "e")
        print(f"{name:<20} {dose_text:>6} {defocus:5.0f} {nominal:7.4f} "
              + " ".join(_fmt(residual[m], 7, 4) if math.isfinite(residual[m])
                         else f"{'refused':>7}" for m in MODES)
              + f" {_fmt(crb, 7, 4)} {_fmt(bayes, 7, 4)} {_fmt(rot, 7, 4)} {_fmt(scl, 6, 3)}"
              + f" {_fmt(ratio['gd'], 6, 1)} {_fmt(ratio['icgd'], 8, 1)}"
              + f" {cal_start:9.4f} {seconds:7.1f} {factor:>3}  {calibration}", flush=True)
        if dose == 1e5:
            at_1e5.append((residual["icgd"], residual["icgd"] / residual["gd"]))
    for name, source in sources.items():
        print(f"bound truth {name}: {source}")
    for reason in reasons:
        print(f"calibration declined {reason}")
    for refusal in refusals:
        print(f"refused {refusal}")
    worst = max((r for r, _ in at_1e5), default=math.nan)
    ratio = max((q for _, q in at_1e5), default=math.nan)
    print(f"worst_default_residual_A_at_1e5={worst:.4f} icgd_over_gd_at_1e5={ratio:.3f} "
          f"calibration_never_worse={'yes' if never_worse else 'no'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
