"""The array-module dispatch: the GPU engine refused where it cannot run (naming the field and
the extra), and on a machine with CuPy and a CUDA device the same kernel on both modules."""

import numpy as np
import pytest
import scipy.fft
from test_engine_simultaneous import _overlapping_problem

from icgd_core.config import ConfigError, Device, EngineConfig, PositionsConfig, UpdateMode
from icgd_core.engine import (
    GPU_EXTRA,
    EpiePlan,
    array_module,
    epie_iteration,
    gpu_unavailable_reason,
)
from icgd_core.fft import fft2_xp

GPU_REASON = gpu_unavailable_reason()
needs_gpu = pytest.mark.skipif(GPU_REASON is not None, reason=f"no CuPy device: {GPU_REASON}")


@pytest.mark.skipif(GPU_REASON is None, reason="CuPy and a CUDA device are present")
@pytest.mark.parametrize("update", list(UpdateMode))
def test_gpu_without_cupy_or_device_is_refused_with_the_extra(update):
    with pytest.raises(ConfigError, match=r"engine\.device") as raised:
        EpiePlan(np.ones((2, 8, 8)), EngineConfig(device=Device.GPU, update=update))
    assert raised.value.field == "engine.device"
    assert GPU_EXTRA in str(raised.value)
    assert GPU_REASON in str(raised.value)
    assert GPU_EXTRA == "pip install 'icgd[gpu]'"
    with pytest.raises(ConfigError, match=r"engine\.device"):
        array_module(Device.GPU)


@needs_gpu
def test_gpu_runs_the_simultaneous_update_only():
    with pytest.raises(ConfigError, match=r"engine\.update") as raised:
        EpiePlan(np.ones((2, 8, 8)), EngineConfig(device=Device.GPU))
    assert raised.value.field == "engine.update"


def test_fft2_xp_on_numpy_is_the_orthonormal_transform_in_place():
    rng = np.random.default_rng(0)
    data = (rng.normal(size=(3, 8, 8)) + 1j * rng.normal(size=(3, 8, 8))).astype(np.complex64)
    work = data.copy()
    assert fft2_xp(work, forward=True) is work
    np.testing.assert_allclose(work, scipy.fft.fft2(data, norm="ortho"), atol=1e-5)
    np.testing.assert_allclose(fft2_xp(work, forward=False), data, atol=1e-5)


@needs_gpu
def test_fft2_xp_on_cupy_equals_numpy():
    arrays = array_module(Device.GPU)
    rng = np.random.default_rng(0)
    data = (rng.normal(size=(3, 8, 8)) + 1j * rng.normal(size=(3, 8, 8))).astype(np.complex64)
    for forward in (True, False):
        device = fft2_xp(arrays.to_device(data, copy=True), forward=forward)
        host = fft2_xp(data.copy(), forward=forward)
        np.testing.assert_allclose(arrays.to_host(device), host, atol=1e-5)


@needs_gpu
def test_one_kernel_gives_the_same_pass_on_both_modules():
    patterns, state = _overlapping_problem()
    results = []
    for device in (Device.CPU, Device.GPU):
        plan = EpiePlan(patterns, EngineConfig(update=UpdateMode.SIMULTANEOUS, device=device,
                                               batch_size=9))
        results.append(epie_iteration(plan, state, rng=np.random.default_rng(3),
                                      update_object=True, update_probe=True,
                                      position_step=PositionsConfig()))
    host, device = results
    assert isinstance(device.state.object, np.ndarray)  # the state comes back to the host
    change = np.max(np.abs(host.state.object - state.object))
    assert np.max(np.abs(device.state.object - host.state.object)) < 1e-4 * change
    np.testing.assert_allclose(device.state.probe, host.state.probe, atol=1e-5)
    np.testing.assert_allclose(device.shifts_A, host.shifts_A, rtol=1e-3,
                               atol=1e-4 * np.abs(host.shifts_A).max())
    assert device.error == pytest.approx(host.error, rel=1e-5)
