"""The public face of `icgd_core`: five names, each the object of its home module, loaded lazily."""

import importlib
import subprocess
import sys

import numpy as np
import pytest

import icgd_core

FUNCTIONS = {
    "Config": ("icgd_core.config", "ReconstructionConfig"),
    "calibrate": ("icgd_core.calibration.calibrate", "calibrate"),
    "load_dataset": ("icgd_core.io.load", "load_dataset"),
    "reconstruct": ("icgd_core.workflow", "reconstruct"),
}


def _run(code: str) -> str:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return done.stdout.strip()


def test_all_lists_exactly_the_public_face():
    assert sorted(icgd_core.__all__) == sorted([*FUNCTIONS, "simulate"])
    assert set(icgd_core.__all__) <= set(dir(icgd_core))


@pytest.mark.parametrize("name", sorted(FUNCTIONS))
def test_each_name_is_the_object_of_its_home(name):
    module, attribute = FUNCTIONS[name]
    expected = getattr(importlib.import_module(module), attribute)
    assert getattr(icgd_core, name) is expected


def test_config_is_the_reconstruction_config():
    from icgd_core.config import example_config

    config = icgd_core.Config.model_validate(example_config().model_dump())
    assert config == example_config()


def test_simulate_is_the_package_and_calls_its_function():
    from icgd_core.simulate import ErrorCase, SimulationParams
    from icgd_core.simulate.patterns import simulate

    assert icgd_core.simulate is sys.modules["icgd_core.simulate"]
    assert icgd_core.simulate.simulate is simulate
    params = SimulationParams(scan_shape=(2, 3), detector_px=32, dose_e_per_A2=1e4)
    direct = simulate(ErrorCase.MIXTURE, params, np.random.default_rng(5))
    called = icgd_core.simulate(ErrorCase.MIXTURE, params, np.random.default_rng(5))
    np.testing.assert_array_equal(called.patterns, direct.patterns)
    np.testing.assert_array_equal(called.positions_true_A, direct.positions_true_A)


def test_importing_the_package_loads_no_numerics():
    heavy = _run(
        "import sys, icgd_core;"
        "print(sorted({'numpy', 'scipy', 'pydantic', 'h5py', 'zarr'} & set(sys.modules)))"
    )
    assert heavy == "[]"


def test_the_names_do_not_depend_on_what_was_imported_first():
    code = (
        "import icgd_core.simulate.patterns as p, icgd_core.io.load as io, icgd_core as c;"
        "print(c.simulate.simulate is p.simulate, c.load_dataset is io.load_dataset)"
    )
    assert _run(code) == "True True"


def test_unknown_names_are_attribute_errors():
    with pytest.raises(AttributeError, match="no attribute 'reconstructs'"):
        _ = icgd_core.reconstructs
