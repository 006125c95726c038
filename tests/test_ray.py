"""Ray: a local 2-worker instance gives the single-process ground truth, bit for bit."""

import warnings

import numpy as np
import pytest
from rl_roa.envs import default_grid, get_controller
from rl_roa.envs.ground_truth import ground_truth_roa

from rl_roa.parallel import ParallelWarning, parallel_map

PEND = "rl_roa/Pendulum-v0"


def _square(x):
    return x * x


def test_parallel_map_without_ray_address_is_a_plain_map():
    assert parallel_map(_square, range(5)) == [0, 1, 4, 9, 16]
    with pytest.raises(TypeError, match="ray_address"):
        parallel_map(_square, [1], ray_address=3)


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    if started:
        ray.shutdown()


def test_local_ray_ground_truth_equals_single_process(local_ray):
    assert local_ray.cluster_resources().get("CPU") == 2
    grid = default_grid(PEND, shape=(16, 16))
    ctrl = get_controller(PEND, "lqr")
    kw = dict(horizon=5.0, use_cache=False, progress=False, chunk_size=128)  # 8 chunks
    single = ground_truth_roa(PEND, ctrl, grid, **kw)
    on_ray = ground_truth_roa(PEND, ctrl, grid, ray_address="local", **kw)
    np.testing.assert_array_equal(on_ray.inside, single.inside)
    np.testing.assert_array_equal(on_ray.true_fraction, single.true_fraction)
    assert on_ray.propagations == single.propagations
    assert 0.0 < single.volume_fraction < 1.0
    # (a builtin: the workers cannot import this test module to unpickle _square)
    assert parallel_map(abs, [-3, 1, -2], ray_address="local") == [3, 1, 2]


def test_local_without_ray_falls_back_to_this_process(monkeypatch):
    import rl_roa.parallel as par

    monkeypatch.setattr(par, "ray_available", lambda: False)
    with pytest.warns(ParallelWarning, match="not installed"):
        assert par.parallel_map(_square, [2, 3], ray_address="local") == [4, 9]
    with pytest.raises(ImportError, match="rl-roa\\[ray\\]"), warnings.catch_warnings():
        par.parallel_map(_square, [2], ray_address="auto")
