"""Every `ConfigError` of the geometry and memory checks carries the dotted path of the field to
change (`ConfigError.field`), a real field of `ReconstructionConfig`, named first in the message."""

import json
import pickle

import pytest
from pydantic import BaseModel

from icgd_core.config import ConfigError, ReconstructionConfig, check_geometry, example_config
from icgd_core.memory import check_job_memory

_GIB = 2**30


def _config(**sections) -> ReconstructionConfig:
    data = json.loads(example_config().model_dump_json())
    data["engine"]["upsample"] = 1
    for section, values in sections.items():
        data[section].update(values)
    return ReconstructionConfig.model_validate(data)


def _is_field(path: str) -> bool:
    model = ReconstructionConfig
    for name in path.split("."):
        if model is None or name not in model.model_fields:
            return False
        annotation = model.model_fields[name].annotation
        nested = isinstance(annotation, type) and issubclass(annotation, BaseModel)
        model = annotation if nested else None
    return True


_INV_A = {"detector_pixel_mrad": None, "detector_pixel_invA": 0.5}

CASES = {
    "non-square detector": (
        lambda: check_geometry(_config(), (64, 48)), "data.detector_crop_px"),
    "disc beyond the detector": (
        lambda: check_geometry(_config(experiment={"semiangle_mrad": 70.0}), (64, 64)),
        "experiment.semiangle_mrad"),
    "disc too small (mrad)": (
        lambda: check_geometry(_config(experiment={"detector_pixel_mrad": 20.0}), (64, 64)),
        "experiment.detector_pixel_mrad"),
    "disc too small (1/Å)": (
        lambda: check_geometry(_config(experiment=_INV_A), (64, 64)),
        "experiment.detector_pixel_invA"),
    "probe beyond its window": (
        lambda: check_geometry(_config(experiment={"defocus_A": 400.0}), (64, 64)),
        "experiment.defocus_A"),
    "no overlap": (
        lambda: check_geometry(_config(experiment={"scan_step_A": 50.0}), (64, 64), (4, 4)),
        "experiment.scan_step_A"),
    "object too large": (
        lambda: check_job_memory(_config(experiment={"scan_step_A": 15.0, "defocus_A": 250.0}),
                                 (1000, 1000), (64, 64), 64 * _GIB),
        "experiment.scan_step_A"),
    "upsampled object too large": (
        lambda: check_job_memory(
            _config(experiment={"scan_step_A": 15.0, "defocus_A": 250.0}, engine={"upsample": 2}),
            (1000, 1000), (64, 64), 64 * _GIB),
        "engine.upsample"),
    "patterns too large": (
        lambda: check_job_memory(_config(), (512, 512), (256, 256), 48 * _GIB),
        "data.detector_bin"),
    "upsampled windows too large": (
        lambda: check_job_memory(_config(engine={"upsample": 4}), (4, 4), (1024, 1024), 2 * _GIB),
        "engine.upsample"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_error_carries_the_field_it_names(case):
    check, field = CASES[case]
    with pytest.raises(ConfigError) as info:
        check()
    assert info.value.field == field
    assert str(info.value).startswith(f"{field}: ")
    assert _is_field(field)


def test_the_field_path_check_itself_refuses_a_wrong_path():
    assert _is_field("experiment.scan_step_A")
    assert not _is_field("experiment.scan_step")
    assert not _is_field("experiment.scan_step_A.x")


def test_the_field_survives_pickling_and_defaults_to_none():
    error = ConfigError("engine.upsample: lower it", field="engine.upsample")
    again = pickle.loads(pickle.dumps(error))
    assert (type(again), str(again), again.field) == (ConfigError, str(error), "engine.upsample")
    assert ConfigError("no single field").field is None
