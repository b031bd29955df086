"""The shared Ray session (the sweeps that use it are tested in test_train.py and test_evaluate.py)."""

from __future__ import annotations

import sys

import pytest

from efold_lib.engines import ray_session


def test_without_ray_the_engine_says_how_to_get_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now fails as if it were not installed
    with pytest.raises(RuntimeError, match="pip install"):
        with ray_session(1):
            pass


def test_a_session_it_started_is_shut_down_and_one_running_is_left():
    ray = pytest.importorskip("ray")
    with ray_session(1) as r:
        assert r.is_initialized() and r.cluster_resources().get("CPU") == 1
    assert not ray.is_initialized()
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        with ray_session(1):
            pass
        assert ray.is_initialized()  # not ours: left running
    finally:
        ray.shutdown()
