"""``icgd demo --quick``: the whole service end to end, and iCGD beating conventional GD.

The demo simulates a dataset with a mixture of scan errors, runs it through a real
``icgd serve`` (HTTP upload, worker, results over HTTP) in iCGD and conventional-GD mode with
the same schedule, and prints the RMS position error against the simulation's truth.
"""

import os
import re
import subprocess

import pytest
from _serve import icgd_command

pytestmark = pytest.mark.slow

_RESIDUALS = re.compile(
    r"^residual_rms_A nominal=(?P<nominal>[0-9.e+-]+) gd=(?P<gd>[0-9.e+-]+) "
    r"icgd=(?P<icgd>[0-9.e+-]+)$",
    re.MULTILINE,
)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo-out")
    env = {k: v for k, v in os.environ.items() if not k.startswith("ICGD_")}
    env["ICGD_CACHE_DIR"] = str(out / "cache")
    completed = subprocess.run(
        icgd_command("demo", "--quick", "--quiet", "--out", str(out)),
        capture_output=True,
        text=True,
        timeout=240,
        env=env,
    )
    assert completed.returncode == 0, completed.stdout + completed.stderr
    return out, completed.stdout


def test_demo_prints_residuals_with_icgd_below_nominal_and_conventional_gd(demo):
    _, stdout = demo
    match = _RESIDUALS.search(stdout)
    assert match, stdout
    rms = {k: float(v) for k, v in match.groupdict().items()}
    assert rms["nominal"] > 0.1  # the simulated mixture is several tenths of an Å
    assert rms["icgd"] < rms["nominal"], rms
    assert rms["icgd"] < rms["gd"], rms
    assert "after iCGD" in stdout
    assert "after conventional GD" in stdout


def test_demo_writes_the_workers_plots_reports_and_results(demo):
    import zipfile

    from PIL import Image

    out, stdout = demo
    for mode in ("icgd", "gd"):
        for name in ("phase", "positions", "error"):
            with Image.open(out / f"{mode}-{name}.png") as image:  # the worker's previews
                image.load()
                assert min(image.size) >= 32
                assert image.convert("L").getextrema()[0] != image.convert("L").getextrema()[1]
        report = out / f"{mode}-report.html"
        text = report.read_text(encoding="utf-8")
        assert text.startswith("<!DOCTYPE html>")
        assert 'id="precision"' in text
        assert "data:image/png;base64," in text  # the plots, embedded
        assert str(report.resolve()) in stdout  # the demo ends by naming the report
        assert zipfile.is_zipfile(out / f"{mode}-results.zip")
    assert not list(out.glob("*-corrections.png"))  # the demo draws nothing of its own
