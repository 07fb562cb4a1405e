"""``icgd demo [--quick] [--out DIR]``: the whole service on one machine, end to end.

Starts ``icgd serve`` (server + worker) on a temporary folder and a free loopback port,
simulates a MoS2-like 4D-STEM dataset with a mixture of scan errors (affine, flags and skips,
a smooth distortion, jitter), uploads it over HTTP, runs an iCGD job and a conventional-GD job
with the same schedule, follows them stage by stage, downloads the results and prints the RMS
position error (mean translation removed) before correction, after conventional GD and after
iCGD. Each job's report (``<mode>-report.html``: config, calibration, timings, the worker's
plots and the precision analysis), the worker's preview plots (``<mode>-<plot>.png``) and the
results archive (``<mode>-results.zip``) go to ``--out``.

This command imports the numerical core (to simulate and to score); the client commands do not.
"""

import argparse
import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["FULL", "QUICK", "DemoPlan", "register", "rms_error_A"]


@dataclass(frozen=True)
class DemoPlan:
    """Size of the simulated dataset and the iteration schedule of both jobs."""

    scan_shape: tuple[int, int]
    """``(Ny, Nx)`` scan points."""
    detector_px: int
    """Detector side K, pixels."""
    detector_pixel_mrad: float
    """Detector pixel, mrad (the bright-field disc, 30 mrad, spans ≈ K/2 pixels)."""
    schedule: dict[str, int]
    """``A, B, C, final`` of both jobs."""
    pieces_every: int
    """Line constraint: one more piece per row every this many stage-2 iterations."""
    dose_e_per_A2: float | None = None
    """Electron dose, e/Å², with Poisson counting noise; none = noise-free intensities. (With
    noise, an isotropic scan scale error becomes nearly invisible to every GD method: at
    1e6 e/Å² both modes stall near 0.1 Å.)"""
    seed: int = 7
    """Seed of the simulation's random generator. iCGD's residual is steady across seeds
    (0.0053–0.0059 Å in the seeds tried), conventional GD's varies (0.0046–0.0124 Å)."""


QUICK = DemoPlan(
    scan_shape=(20, 20),
    detector_px=48,
    detector_pixel_mrad=1.8975 * 64 / 48,
    schedule={"A": 10, "B": 60, "C": 80, "final": 10},
    pieces_every=12,
)
"""For the test suite: under a minute on two cores (seed 7: 0.270 Å nominal, conventional GD
0.025 Å, iCGD 0.0087 Å)."""

FULL = DemoPlan(
    scan_shape=(32, 32),
    detector_px=64,
    detector_pixel_mrad=1.8975,
    schedule={"A": 20, "B": 150, "C": 200, "final": 10},
    pieces_every=32,
)
"""The README's demo: the size of the bundled multislice dataset, a few minutes on two cores."""


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="run the service end to end on simulated data: iCGD vs conventional GD",
        description=__doc__.split("\n\n", 2)[1],
    )
    parser.add_argument("--quick", action="store_true", help="a small dataset (< 1 min)")
    parser.add_argument(
        "--out", type=Path, default=Path("icgd-demo"),
        help="folder for the reports (<mode>-report.html), plots and results",
    )
    parser.add_argument(
        "--serve", action="store_true",
        help="keep the server running afterwards to browse the job pages (Ctrl-C stops it)",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(run=_run)


def rms_error_A(positions_A: Any, truth_A: Any) -> float:
    """RMS length of ``positions − truth`` (both ``(N, 2)`` Å) after removing the mean
    translation, which no ptychographic reconstruction can determine."""
    import numpy as np

    diff = np.asarray(positions_A, dtype=np.float64) - np.asarray(truth_A, dtype=np.float64)
    diff -= diff.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextlib.contextmanager
def _embedded_server(storage: Path, log_path: Path) -> Iterator[str]:
    """``icgd serve`` on a free loopback port; yields its URL, stops it on exit."""
    import httpx

    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ICGD_")}
    env["PYTHONUNBUFFERED"] = "1"
    with log_path.open("wb") as log:
        process = subprocess.Popen(
            [sys.executable, "-m", "icgd", "serve", "--storage", str(storage), "--port", str(port)],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
        )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60.0
        while True:
            if process.poll() is not None:
                raise _DemoError(f"icgd serve exited with code {process.returncode}", log_path)
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(f"{url}/healthz", timeout=2.0).status_code == 200:
                    break
            if time.monotonic() > deadline:
                raise _DemoError("icgd serve did not answer /healthz within 60 s", log_path)
            time.sleep(0.1)
        yield url
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=5)


class _DemoError(RuntimeError):
    def __init__(self, message: str, log_path: Path | None = None):
        tail = ""
        if log_path is not None and log_path.exists():
            lines = log_path.read_text(errors="replace").splitlines()[-25:]
            tail = "\nserver log (last lines):\n" + "\n".join(f"  {line}" for line in lines)
        super().__init__(message + tail)


def _simulate(plan: DemoPlan, path: Path):
    import numpy as np

    from icgd_core.simulate import ErrorCase, SimulationParams, simulate
    from icgd_core.simulate.writer import write_simulation_h5

    params = SimulationParams(
        scan_shape=plan.scan_shape,
        detector_px=plan.detector_px,
        detector_pixel_mrad=plan.detector_pixel_mrad,
        scan_step_A=0.3,
        dose_e_per_A2=plan.dose_e_per_A2,
    )
    sim = simulate(ErrorCase.MIXTURE, params, np.random.default_rng(plan.seed))
    write_simulation_h5(sim, path)
    return sim


def _config(sim, plan: DemoPlan, mode: str) -> dict[str, Any]:
    config = sim.to_config().model_dump(mode="json")
    config["mode"] = mode
    config["schedule"] = dict(plan.schedule)
    config["line"] = {**config["line"], "pieces_every": plan.pieces_every}
    return config


def _say(message: str) -> None:
    print(message, flush=True)


def _run(args: argparse.Namespace) -> int:
    try:
        return _demo(args)
    except _DemoError as exc:
        print(f"icgd demo: {exc}", file=sys.stderr)
        return 4


def _demo(args: argparse.Namespace) -> int:
    from icgd.client import Client, IcgdError

    plan = QUICK if args.quick else FULL
    out = args.out.expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.quiet
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="icgd-demo-") as tmp:
        tmp_path = Path(tmp)
        ny, nx = plan.scan_shape
        dose = "noise-free" if plan.dose_e_per_A2 is None else f"{plan.dose_e_per_A2:.0e} e/Å²"
        _say(f"simulating a MoS2-like {ny}×{nx} scan ({plan.detector_px}² detector, {dose}) "
             "with a mixture of scan errors …")
        data_path = tmp_path / "mos2_mixture.h5"
        sim = _simulate(plan, data_path)
        _say("starting the embedded server and worker (icgd serve) …")
        log_path = tmp_path / "server.log"
        with _embedded_server(tmp_path / "storage", log_path) as url, Client(
            url, options=_client_options(tmp_path)
        ) as client:
            _say(f"server at {url}; job pages at {url}/ui/jobs")
            try:
                dataset = client.upload(data_path, name="demo MoS2 mixture", progress=progress)
                info = dataset.info or {}
                _say(f"uploaded dataset {dataset.id}: {info.get('format', '?')} "
                     f"{info.get('shape', '?')} {info.get('dtype', '')}")
                jobs = {
                    mode: client.submit(dataset, _config(sim, plan, mode), labels={"demo": mode})
                    for mode in ("icgd", "gd")
                }
                finals, reports = {}, {}
                for mode, job in jobs.items():
                    _say(f"{_TITLES[mode]}: job {job.id}")
                    job.wait(progress=progress)
                    finals[mode], reports[mode] = _collect(job, mode, out)
            except IcgdError as exc:
                raise _DemoError(f"the demo failed: {exc}", log_path) from exc
            rms = {
                "nominal": rms_error_A(sim.positions_nominal_A, sim.positions_true_A),
                **{mode: rms_error_A(finals[mode], sim.positions_true_A) for mode in finals},
            }
            _summary(rms, reports, out, time.monotonic() - started)
            if args.serve:
                _say(f"serving at {url}/ui/jobs — press Ctrl-C to stop")
                with contextlib.suppress(KeyboardInterrupt):
                    while True:
                        time.sleep(3600)
    return 0


_TITLES = {"icgd": "iCGD", "gd": "conventional GD"}


def _client_options(tmp_path: Path):
    from icgd.client import ClientOptions

    return ClientOptions(resume_file=tmp_path / "uploads.json")


_PLOTS = ("phase", "amplitude", "probe", "positions", "error")


def _collect(job, mode: str, out: Path) -> tuple[Any, Path | None]:
    """Download the results, the worker's plots and the report; return the final positions
    (read over HTTP) and the report's path (none when the worker wrote no report)."""
    import numpy as np

    from icgd.client import NotFound

    job.download(out / f"{mode}-results.zip")
    final = np.asarray(job.results()["positions/final"][:])
    for name in _PLOTS:
        with contextlib.suppress(NotFound):
            (out / f"{mode}-{name}.png").write_bytes(job.preview(name))
    try:
        report = job.save_report(out / f"{mode}-report.html")
    except NotFound:
        _say(f"  (job {job.id} has no report: see the server log)")
        report = None
    return final, report


def _summary(rms: dict[str, float], reports: dict[str, Path | None], out: Path,
             elapsed_s: float) -> None:
    _say("")
    _say("RMS position error, mean translation removed:")
    _say(f"  before correction (nominal)  {rms['nominal']:.4f} Å")
    _say(f"  after conventional GD        {rms['gd']:.4f} Å")
    _say(f"  after iCGD                   {rms['icgd']:.4f} Å")
    _say(f"residual_rms_A nominal={rms['nominal']:.6f} gd={rms['gd']:.6f} icgd={rms['icgd']:.6f}")
    _say(f"plots and results in {out} ({elapsed_s:.0f} s in all)")
    for mode, path in reports.items():
        if path is not None:
            _say(f"report ({_TITLES[mode]}): {path}")
