"""Time-to-accuracy benchmark (issue #13): wall time and iterations until the positions reach a
residual against the truth, and seconds per iteration and peak memory of a large scan.

    python tests/benchmarks/bench_time_to_accuracy.py [--A 10 --B 150 --C 200 --final 10]
        [--only noise_free,dose1e5,synthetic] [--configs default,fastest,converged]
        [--scan 128] [--detector 128] [--iterations 3] [--quick]

Rows ``noise_free`` (``mos2_df0A_32x32_h_mixture.h5``; thresholds 0.01 and 0.005 Å) and
``dose1e5`` (``..._dose1e5.h5``; 0.05 Å, and 0.1 Å to show where it gets) run iCGD with two
configs: ``default`` (only the experiment, from the file's attributes, and the schedule set),
``fastest`` (the default plus :data:`FASTEST`) and ``converged`` (the default plus
:data:`CONVERGED`: ``schedule.stopping = converged``, the schedule's counts upper bounds);
``--configs`` picks some. Each config's row ends with the iteration each stage ended at. The
residual is the RMS distance to ``positions_true`` after removing the mean translation, Å,
evaluated after every iteration (a checkpoint per iteration).

"Reaches a threshold" means: the first iteration after which the current positions are below it
**and stay below until the end**. iCGD's positions are not monotone: stage 3 runs plain GD, and
at C the positions restart from B's state plus the HPF shifts, so a residual that dips below a
threshold in stage 2 or 3 can rise again; such a dip does not count. Stage 4 keeps the positions
fixed, so the final residual is that of the restarted positions. ``-`` = not reached. Seconds are
the run's own, from the call of ``reconstruct`` (upsample decision and calibration included):
the time spent taking each checkpoint and in this script's handler is subtracted.

Row ``synthetic``: the simulator's mixture at ``--scan`` × ``--scan`` positions with a
``--detector``² detector, written to a temporary HDF5 file and reconstructed in a child process
(``load_dataset(..., single_use=True)``, as the command line does) for ``--iterations``
iterations of iCGD stage 2 (default config otherwise); it reports seconds per iteration (mean
over the iterations after the first), the child's peak RSS (``ru_maxrss``) and that over the
float32 amplitudes (``scan² detector² × 4`` bytes; × ``upsample²`` is not counted).

``--quick``: a smoke run (``noise_free`` with a 2/6/8/2 schedule and a 16 × 16 synthetic scan
with a 64² detector, 2 iterations) that checks the script, not the numbers.

The last line is ``seconds_to_0.01A=<x> seconds_per_iteration_128x128=<y>
peak_rss_over_data=<z>``: the ``fastest`` config's seconds to 0.01 Å on ``noise_free`` (``nan``
if not reached or not run) and the synthetic row's numbers (named 128x128 whatever ``--scan``).
"""

import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from bench_accuracy import SHARED, rms_error_A, schedule_of
from bench_dose import _experiment_of

from icgd_core.config import DataConfig, ReconstructionConfig, ScheduleConfig
from icgd_core.io import load_dataset
from icgd_core.simulate import ErrorCase, SimulationParams, simulate
from icgd_core.simulate.writer import write_simulation_h5
from icgd_core.workflow import reconstruct

SHARED_ROWS = (
    ("noise_free", "mos2_df0A_32x32_h_mixture.h5", (0.01, 0.005)),
    ("dose1e5", "mos2_df0A_32x32_h_mixture_dose1e5.h5", (0.1, 0.05)),
)
ROWS = (*(name for name, _, _ in SHARED_ROWS), "synthetic")

# Measured on noise_free, schedule 10/150/200/10, iterations to 0.01 / 0.005 Å (stay below):
# default (alpha_pos 1) 53 / 96 (29.0 s to 0.01 Å), alpha_pos 2: 41 / 71 (20.6 s), alpha_pos
# 2 with A 5: 33 / 62 (18.0 s), all ending at 0.0033–0.0034 Å; alpha_pos 2.5 ends at 0.0092 Å;
# since EQ5's denominator counts the measured frequencies (positions.denominator). Before, with it
# over the whole window: default 65 / 106; alpha_pos 2: 42 / 78; alpha_pos 3: 46 / never
# (ends at 0.0064 Å); alpha_pos 4: never (stalls at 0.015 Å); alpha_pos 2 with max_step_px
# 1.0: 42 / 79 (the clip does not bind). On dose1e5 (upsample 1, where the denominator changes
# nothing) alpha_pos 2 ends at 0.089 Å against the default's 0.086.
# Seconds per iteration: every 22 Å window of these 9.3 Å scans overlaps every other, so each
# batch holds one position and engine.batch_size cannot change anything; engine.workers = 1
# runs as fast as the default; complex128 costs about 16 s per stage-2 iteration against 0.9 s;
# upsample 1 runs about 3x faster per iteration but ends near 0.035 Å (README), above 0.01.
FASTEST: dict = {"positions": {"alpha_pos": 2.0}, "schedule": {"A": 5}}
"""Overrides of the default config (sections as JSON data) that reach the thresholds soonest."""
CONVERGED: dict = {"schedule": {"stopping": "converged"}}
"""Overrides of the default config: stages end by measured convergence, the counts as bounds."""
CONFIGS = {"default": {}, "fastest": FASTEST, "converged": CONVERGED}

_DEFAULT_SCHEDULE = (10, 150, 200, 10)
_QUICK_SCHEDULE = (2, 6, 8, 2)


@dataclass(frozen=True)
class _Trace:
    """Residual (Å) and the run's own seconds after each iteration (index 0 = iteration 1)."""

    residual_A: tuple[float, ...]
    seconds: tuple[float, ...]
    upsample: int | None
    stage_ends: tuple[int, ...] = ()


def _merged(base: dict, overrides: dict) -> dict:
    """``base`` with ``overrides`` merged in, section by section (new dicts; inputs untouched)."""
    out = dict(base)
    for key, value in overrides.items():
        out[key] = _merged(base[key], value) if isinstance(value, dict) else value
    return out


def _config(experiment, schedule: dict, overrides: dict) -> ReconstructionConfig:
    default = ReconstructionConfig(experiment=experiment, schedule=ScheduleConfig(**schedule))
    return ReconstructionConfig.model_validate(_merged(default.model_dump(mode="json"),
                                                       overrides))


def _positions_of(checkpoint) -> np.ndarray:
    """A checkpoint's current positions, Å: ``state.positions_A`` (or, in the checkpoint layout
    before the engine state was nested, ``positions_A``), so the baseline runs this too."""
    state = getattr(checkpoint, "state", None)
    return checkpoint.positions_A if state is None else state.positions_A


def _traced_run(dataset, config: ReconstructionConfig) -> _Trace:
    """Run ``config`` on ``dataset`` with a checkpoint per iteration; the residual after each."""
    truth = dataset.positions_true_A
    residual: list[float] = []
    seconds: list[float] = []
    clock = {"overhead": 0.0, "report": 0.0}

    def on_report(_report) -> None:
        clock["report"] = time.perf_counter()

    def on_checkpoint(checkpoint) -> None:
        # ``report`` was stamped right before the snapshot was taken: that copy is ours too
        seconds.append(clock["report"] - started - clock["overhead"])
        residual.append(rms_error_A(_positions_of(checkpoint), truth))
        if checkpoint.next_iteration != len(residual):
            raise RuntimeError(f"checkpoint at {checkpoint.next_iteration}, expected "
                               f"{len(residual)}: one per iteration")
        clock["overhead"] += time.perf_counter() - clock["report"]

    started = time.perf_counter()
    result = reconstruct(dataset, config, callback=on_report, on_checkpoint=on_checkpoint,
                         checkpoint_every=1)
    seconds.append(time.perf_counter() - started - clock["overhead"])
    residual.append(rms_error_A(result.positions_final_A, truth))
    factor = (result.upsample or {}).get("factor")
    ends = tuple(getattr(result, "stage_ends", {}).values())  # absent before stopping rules
    return _Trace(tuple(residual), tuple(seconds), factor, ends)


def _reached(trace: _Trace, threshold_A: float) -> tuple[int, float] | None:
    """(iterations, seconds) after which the residual stays below ``threshold_A``; or none."""
    above = [i for i, r in enumerate(trace.residual_A) if not r < threshold_A]
    first = above[-1] + 1 if above else 0
    if first >= len(trace.residual_A):
        return None
    return first + 1, trace.seconds[first]


def _shared_rows(names: set[str], schedule: dict, configs: dict[str, dict]) -> float:
    """Print the threshold table; return the ``fastest`` seconds to 0.01 Å on ``noise_free``."""
    if not names & {name for name, _, _ in SHARED_ROWS}:
        return math.nan
    print(f"{'row':<11} {'config':<9} {'up':>2} {'threshold':>9} {'iters':>5} {'seconds':>8} "
          f"{'final_A':>8} {'total_it':>8} {'total_s':>8} stage_ends")
    to_001 = math.nan
    for name, file_name, thresholds in SHARED_ROWS:
        if name not in names:
            continue
        path = SHARED / file_name
        experiment = _experiment_of(path)
        dataset = load_dataset(path, DataConfig(), experiment)
        for label, overrides in configs.items():
            trace = _traced_run(dataset, _config(experiment, schedule, overrides))
            for threshold in thresholds:
                hit = _reached(trace, threshold)
                its, secs = ("-", "-") if hit is None else (f"{hit[0]}", f"{hit[1]:.1f}")
                print(f"{name:<11} {label:<9} {trace.upsample or '?':>2} {threshold:9.3f} "
                      f"{its:>5} {secs:>8} {trace.residual_A[-1]:8.4f} "
                      f"{len(trace.residual_A):8d} {trace.seconds[-1]:8.1f} "
                      f"{'/'.join(map(str, trace.stage_ends))}", flush=True)
                if name == "noise_free" and label == "fastest" and threshold == 0.01 and hit:
                    to_001 = hit[1]
    return to_001


def _synthetic_child(path: str, iterations: int, overrides: dict) -> None:
    """In the child: reconstruct ``path`` single-use; print seconds/iteration and peak RSS."""
    experiment = _experiment_of(path)
    dataset = load_dataset(path, DataConfig(), experiment, single_use=True)
    amplitude_bytes = int(np.prod(dataset.patterns.shape)) * 4
    schedule = {"A": 0, "B": iterations, "C": iterations, "final": 0}
    stamps: list[float] = []
    started = time.perf_counter()
    result = reconstruct(dataset, _config(experiment, schedule, overrides),
                         callback=lambda _report: stamps.append(time.perf_counter()))
    total = time.perf_counter() - started
    steps = np.diff(stamps[-iterations:]) if iterations > 1 else np.array([total])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB
    print(json.dumps({"seconds_per_iteration": float(np.mean(steps)), "seconds_total": total,
                      "peak_rss_bytes": peak, "amplitude_bytes": amplitude_bytes,
                      "upsample": (result.upsample or {}).get("factor")}))


def _synthetic_row(scan: int, detector: int, iterations: int, overrides: dict) -> tuple:
    """Simulate, write, reconstruct in a child; print the row; (s/iteration, peak/data)."""
    started = time.perf_counter()
    params = SimulationParams(scan_shape=(scan, scan), detector_px=detector,
                              detector_pixel_mrad=1.8975 * 64 / detector)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "synthetic.h5"
        sim = simulate(ErrorCase.MIXTURE, params, np.random.default_rng(7))
        write_simulation_h5(sim, path)
        del sim
        simulated = time.perf_counter() - started
        child = subprocess.run(
            [sys.executable, __file__, "--synthetic-child", str(path),
             "--iterations", str(iterations), "--overrides", json.dumps(overrides)],
            capture_output=True, text=True)
        if child.returncode != 0:
            sys.stderr.write(child.stderr)
            raise RuntimeError(f"the synthetic child failed (exit {child.returncode})")
    out = json.loads(child.stdout.strip().splitlines()[-1])
    ratio = out["peak_rss_bytes"] / out["amplitude_bytes"]
    print(f"synthetic {scan}x{scan} scan, {detector}^2 detector: simulated in {simulated:.1f} s; "
          f"{iterations} iterations (stage 2, upsample {out['upsample']}) in "
          f"{out['seconds_total']:.1f} s, {out['seconds_per_iteration']:.2f} s/iteration, "
          f"peak RSS {out['peak_rss_bytes'] / 2**20:.0f} MiB over "
          f"{out['amplitude_bytes'] / 2**20:.0f} MiB amplitudes = {ratio:.2f}", flush=True)
    return out["seconds_per_iteration"], ratio


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for key, default in zip(("A", "B", "C", "final"), _DEFAULT_SCHEDULE, strict=True):
        parser.add_argument(f"--{key}", type=int, default=None, help=f"default {default}")
    parser.add_argument("--only", default=",".join(ROWS), help="comma-separated rows")
    parser.add_argument("--configs", default=",".join(CONFIGS),
                        help="comma-separated configs of the shared rows")
    parser.add_argument("--scan", type=int, default=128, help="synthetic scan side, positions")
    parser.add_argument("--detector", type=int, default=128, help="synthetic detector side, px")
    parser.add_argument("--iterations", type=int, default=3, help="synthetic iterations")
    parser.add_argument("--quick", action="store_true", help="a smoke run (under a minute)")
    parser.add_argument("--synthetic-child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--overrides", default="{}", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.synthetic_child is not None:
        _synthetic_child(args.synthetic_child, args.iterations, json.loads(args.overrides))
        return 0
    short = _QUICK_SCHEDULE if args.quick else _DEFAULT_SCHEDULE
    for key, default in zip(("A", "B", "C", "final"), short, strict=True):
        if getattr(args, key) is None:
            setattr(args, key, default)
    names = set(args.only.split(","))
    if unknown := names - set(ROWS):
        print(f"--only: unknown rows {sorted(unknown)}; known: {list(ROWS)}", file=sys.stderr)
        return 2
    if args.quick:
        names &= {"noise_free", "synthetic"}
        args.scan, args.detector, args.iterations = 16, 64, 2
    schedule = schedule_of(args)
    chosen = args.configs.split(",")
    if unknown := set(chosen) - set(CONFIGS):
        print(f"--configs: unknown {sorted(unknown)}; known: {list(CONFIGS)}", file=sys.stderr)
        return 2
    configs = {label: CONFIGS[label] for label in chosen}
    print(f"schedule {schedule}; fastest = default + {json.dumps(FASTEST)}"
          f"{'; quick smoke run' if args.quick else ''}")
    to_001 = _shared_rows(names, schedule, configs)
    per_iteration = ratio = math.nan
    if "synthetic" in names:
        per_iteration, ratio = _synthetic_row(args.scan, args.detector, args.iterations, {})
    print(f"seconds_to_0.01A={to_001:.1f} seconds_per_iteration_128x128={per_iteration:.2f} "
          f"peak_rss_over_data={ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
