"""The Ray executor on a local Ray instance started here gives the files local
processes give (PP scores and pseudo-labels), a few frames only."""

from __future__ import annotations

import numpy as np
import pytest

from modest_bench.dataset import Dataset
from modest_bench.reference.pp_score import compute_pp_scores, load_pp_score
from modest_bench.reference.pseudo_labels import filter_pseudo_labels
from test_pp_score import build_world, copy_world
from test_pseudo_labels import write_predictions

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    yield
    ray.shutdown()


def test_ray_equals_local(tmp_path, local_ray):
    world = build_world(tmp_path / "w", n_origin=3)
    a = copy_world(world, tmp_path / "local")
    b = copy_world(world, tmp_path / "ray")
    compute_pp_scores(a, workers=2, chunk=1, progress=False)
    compute_pp_scores(b, workers=2, chunk=1, executor="ray", progress=False)
    frames = list(Dataset(a).traversals)
    assert len(frames) == 3
    for f in frames:
        np.testing.assert_array_equal(load_pp_score(b, f), load_pp_score(a, f), err_msg=f)
    for data in (a, b):
        write_predictions(data, data / "pred")
    la = filter_pseudo_labels(a, a / "pred", a / "pl", workers=2, progress=False)
    lb = filter_pseudo_labels(b, b / "pred", b / "pl", workers=2, executor="ray", progress=False)
    assert {p.name: p.read_text() for p in la.iterdir()} == {p.name: p.read_text() for p in lb.iterdir()}


def test_ray_worker_errors_keep_their_class(tmp_path, local_ray):
    from modest_bench.errors import DataError

    data = build_world(tmp_path / "w", n_origin=2)
    ds = Dataset(data)
    origin = ds.split("train")[0]
    ds.path("velodyne", origin, ".bin").write_bytes(b"")
    with pytest.raises(DataError, match=f"frame {origin}: empty scan"):
        compute_pp_scores(data, workers=2, chunk=1, executor="ray", progress=False)
