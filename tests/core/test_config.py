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
    assert data["schedule"] == {"A": 50, "B": 1850, "C": 2150, "final": 100}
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
