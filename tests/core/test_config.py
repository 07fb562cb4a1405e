"""The config rejects what cannot work, naming the field and the fix."""

import json
import math

import pytest
from pydantic import ValidationError

from icgd_core.config import (
    ConfigError,
    ReconstructionConfig,
    check_geometry,
    example_config,
)


def _base() -> dict:
    return json.loads(example_config().model_dump_json())


def _error_locs(exc: ValidationError) -> set[tuple]:
    return {tuple(e["loc"]) for e in exc.errors()}


def test_example_is_complete_and_round_trips():
    data = _base()
    assert data["schedule"] == {
        "A": 50, "B": 1850, "C": 2150, "final": 100, "stopping": "fixed",
        "min_stage_iterations": 20, "window": 10, "error_decrease": 0.01, "shift_tol_A": 0.001,
    }
    assert data["affine"]["weight"] == 4.0
    assert data["line"]["weight"] == 0.5
    assert data["line"]["pieces_every"] == 400
    assert ReconstructionConfig.model_validate(data) == example_config()


def test_unknown_key_is_named():
    data = _base()
    data["engine"]["alpah"] = 0.5
    with pytest.raises(ValidationError) as info:
        ReconstructionConfig.model_validate(data)
    assert ("engine", "alpah") in _error_locs(info.value)


def test_nan_is_rejected():
    data = _base()
    data["experiment"]["semiangle_mrad"] = math.nan
    with pytest.raises(ValidationError) as info:
        ReconstructionConfig.model_validate(data)
    assert ("experiment", "semiangle_mrad") in _error_locs(info.value)


def test_negative_iterations_are_rejected():
    data = _base()
    data["schedule"]["final"] = -1
    with pytest.raises(ValidationError) as info:
        ReconstructionConfig.model_validate(data)
    assert ("schedule", "final") in _error_locs(info.value)


def test_schedule_order_names_both_fields():
    data = _base()
    data["schedule"].update(A=100, B=50)
    with pytest.raises(ValidationError, match=r"schedule\.B \(50\) must be ≥ schedule\.A"):
        ReconstructionConfig.model_validate(data)


def test_detector_sampling_needs_exactly_one_unit():
    data = _base()
    data["experiment"]["detector_pixel_invA"] = 0.045
    with pytest.raises(ValidationError, match="exactly one of detector_pixel_mrad"):
        ReconstructionConfig.model_validate(data)


def test_config_is_frozen():
    config = example_config()
    with pytest.raises(ValidationError):
        config.seed = 3


def test_geometry_of_the_bundled_experiment():
    """80 kV, 1.8975 mrad pixels on 64 px: dx = 0.343848 Å (shared/data README)."""
    geometry = check_geometry(example_config(), (64, 64))
    assert geometry.pixel_size_A == pytest.approx(0.343848, rel=1e-5)
    assert geometry.aperture_radius_px == pytest.approx(30 / 1.8975, rel=1e-9)
    assert geometry.window_px == geometry.detector_px == 64


def test_upsampled_geometry_keeps_the_window_in_angstrom():
    data = _base()
    data["engine"]["upsample"] = 2
    geometry = check_geometry(ReconstructionConfig.model_validate(data), (64, 64))
    assert (geometry.window_px, geometry.detector_px) == (128, 64)
    assert geometry.pixel_size_A == pytest.approx(0.343848 / 2, rel=1e-5)
    assert geometry.window_px * geometry.pixel_size_A == pytest.approx(22.006, rel=1e-4)
    assert geometry.aperture_radius_px == pytest.approx(30 / 1.8975, rel=1e-9)  # detector px
    for bad in (0, 5, 1.5):
        data["engine"]["upsample"] = bad
        with pytest.raises(ValidationError, match="upsample"):
            ReconstructionConfig.model_validate(data)


def test_probe_larger_than_window_is_rejected():
    data = _base()
    data["experiment"]["defocus_A"] = 400.0  # 400 Å × 30 mrad = 12 Å radius > 22 Å window
    with pytest.raises(ConfigError, match=r"experiment\.defocus_A"):
        check_geometry(ReconstructionConfig.model_validate(data), (64, 64))


def test_aperture_larger_than_detector_is_rejected():
    data = _base()
    data["experiment"]["semiangle_mrad"] = 70.0  # 36.9 px radius on a 64 px detector
    with pytest.raises(ConfigError, match=r"experiment\.semiangle_mrad"):
        check_geometry(ReconstructionConfig.model_validate(data), (64, 64))


def test_non_square_detector_is_rejected():
    with pytest.raises(ConfigError, match="detector_crop_px"):
        check_geometry(example_config(), (64, 48))


def test_schema_documents_every_field():
    schema = ReconstructionConfig.json_schema()
    for name, definition in schema["$defs"].items():
        for field, spec in definition.get("properties", {}).items():
            assert spec.get("description"), f"{name}.{field} has no description"


# -- the scan: overlap of the illumination --------------------------------------------------


def _with(section: str, **values) -> ReconstructionConfig:
    data = _base()
    data[section].update(values)
    return ReconstructionConfig.model_validate(data)


@pytest.mark.parametrize("step", [50.0, 10000.0])
def test_a_scan_step_without_overlap_is_rejected(step):
    config = _with("experiment", scan_step_A=step)
    check_geometry(config, (64, 64))  # the detector alone is fine (e.g. for a simulation)
    with pytest.raises(ConfigError, match=r"^experiment\.scan_step_A: .*overlapping") as info:
        check_geometry(config, (64, 64), (4, 4))
    assert "diameter (≈ 3.40 Å; its window is 22.0 Å)" in str(info.value)


def test_the_overlap_threshold_is_the_probe_diameter():
    """The illuminated disc (radius ``probe_radius_A``: defocus spread + twice the Airy radius)
    of neighbouring positions overlaps only below one diameter; defocus widens it."""
    geometry = check_geometry(example_config(), (64, 64))
    diameter = 2 * geometry.probe_radius_A
    check_geometry(_with("experiment", scan_step_A=0.99 * diameter), (64, 64), (4, 4))
    with pytest.raises(ConfigError, match="scan_step_A"):
        check_geometry(_with("experiment", scan_step_A=diameter), (64, 64), (4, 4))
    defocused = _with("experiment", scan_step_A=5.0, defocus_A=100.0)  # 3 Å + 1.7 Å radius
    check_geometry(defocused, (64, 64), (4, 4))
    check_geometry(_with("experiment", scan_step_A=50.0), (64, 64), (1, 1))  # one position


# -- memory a job needs (icgd_core.memory) ----------------------------------------------------


def test_memory_estimate_counts_patterns_object_and_engine():
    from icgd_core.memory import (
        CALIBRATION_WORK_BYTES,
        PROCESS_BASE_BYTES,
        estimate_job_memory,
        estimate_job_memory_bytes,
    )

    config = example_config()
    est = estimate_job_memory(config, (32, 32), (64, 64))
    stack = 32 * 32 * 64 * 64 * 4
    assert est.patterns == stack + CALIBRATION_WORK_BYTES  # the stack once (amplitudes in place)
    no_cal = _with("calibration", enabled=False)
    assert estimate_job_memory(no_cal, (32, 32), (64, 64)).patterns == stack
    assert estimate_job_memory(config, (32, 32), (64, 64), load_bytes=10**9).patterns == 10**9
    double_patterns = estimate_job_memory(
        _with("engine", precision="complex128"), (32, 32), (64, 64)
    ).patterns
    assert double_patterns == 3 * stack + CALIBRATION_WORK_BYTES  # float64 amplitudes beside
    assert est.base == PROCESS_BASE_BYTES
    assert est.total == est.patterns + est.object + est.engine + est.base
    assert estimate_job_memory_bytes(config, (32, 32), (64, 64)) == est.total
    assert est.field_of_view_A == pytest.approx((31 * 0.3, 31 * 0.3))
    double = estimate_job_memory(_with("engine", precision="complex128"), (32, 32), (64, 64))
    assert double.object == 2 * est.object


def test_memory_estimate_object_covers_the_engines_grid():
    """The estimate's object grid holds the one the engine builds for the raster."""
    import numpy as np

    from icgd_core.engine import HALO_PX, initial_state
    from icgd_core.io import raster_positions
    from icgd_core.memory import estimate_job_memory

    assert HALO_PX == 1  # icgd_core.memory's copy
    from icgd_core.constraints.hpf import MAX_FIT_PEAKS
    from icgd_core.memory import HPF_MAX_FIT_PEAKS

    assert HPF_MAX_FIT_PEAKS == MAX_FIT_PEAKS  # icgd_core.memory's copy
    for upsample, rotation in ((1, 0.0), (2, 30.0)):
        config = _with("engine", upsample=upsample)
        config = config.model_copy(
            update={
                "experiment": config.experiment.model_copy(update={"scan_rotation_deg": rotation})
            }
        )
        geometry = check_geometry(config, (32, 32))
        positions = raster_positions((20, 30), 0.3, rotation_deg=rotation)
        patterns = np.ones((600, 32, 32), np.float32)
        state = initial_state(patterns, positions, geometry, config.experiment, config.data)
        est = estimate_job_memory(config, (20, 30), (32, 32))
        assert est.pixel_size_A == pytest.approx(geometry.pixel_size_A)
        for mine, engine in zip(est.object_shape, state.object.shape, strict=True):
            assert engine <= mine <= engine + 4


def test_a_field_of_view_too_large_for_memory_names_the_step():
    from icgd_core.memory import check_job_memory

    # a defocused 18 Å probe (in its 22 Å window) at 15 Å steps overlaps; 1000 x 1000 positions
    # make a 15000 Å field of view: a 48000-pixel-square object (147 GB in 8 copies)
    config = _with("experiment", scan_step_A=15.0, defocus_A=250.0)
    check_geometry(config, (64, 64), (1000, 1000))
    with pytest.raises(ConfigError, match=r"^experiment\.scan_step_A: the job needs about") as e:
        check_job_memory(config, (1000, 1000), (64, 64), 64 * 2**30)
    assert "but a job may use at most 64 GiB here" in str(e.value)
    assert "1000×1000 positions at 15 Å" in str(e.value)
    upsampled = config.model_copy(
        update={"engine": config.engine.model_copy(update={"upsample": 2})}
    )
    with pytest.raises(ConfigError, match=r"^engine\.upsample: "):
        check_job_memory(upsampled, (1000, 1000), (64, 64), 64 * 2**30)


def test_patterns_too_large_for_memory_name_the_detector_binning():
    from icgd_core.memory import check_job_memory

    config = example_config()  # 512 x 512 positions of 256 x 256 px: 64 GiB, held once
    with pytest.raises(ConfigError, match=r"^data\.detector_bin: .*data\.detector_crop_px"):
        check_job_memory(config, (512, 512), (256, 256), 48 * 2**30)
    assert check_job_memory(config, (512, 512), (64, 64), 48 * 2**30).total < 48 * 2**30


def test_a_large_upsampled_window_names_upsample():
    from icgd_core.memory import check_job_memory

    config = _with("engine", upsample=4)  # 4 x 1024 px windows: 1 per batch, ~1.3 GiB each
    with pytest.raises(ConfigError, match=r"^engine\.upsample: .*4096 px"):
        check_job_memory(config, (4, 4), (1024, 1024), 2 * 2**30)


def test_default_memory_limit_is_three_quarters_of_the_machine():
    import os

    from icgd_core.memory import default_memory_limit_bytes

    physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    limit = default_memory_limit_bytes()
    assert limit is not None
    assert 0 < limit <= 0.75 * physical
    assert default_memory_limit_bytes(0.5) == pytest.approx(limit * 2 / 3, rel=1e-6)
