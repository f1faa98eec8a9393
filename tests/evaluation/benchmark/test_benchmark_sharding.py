"""The benchmark in-process and on local Dask clusters: the same numbers whatever the workers and the
chunk size, a killed worker's chunk retried, and a clear message without Dask."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from navintent_torch.evaluation.benchmark import BenchmarkConfig
from navintent_torch.evaluation.benchmark.runner import score_chunk
from navintent_torch.evaluation.benchmark.sharding import DaskUnavailable
from navintent_torch.testing import DieOnce
from navintent_torch.workflows.benchmark import run_benchmark


def _scene_dir(tmp_path):
    """A tiny ETH/UCY folder: a 'hotel' file of 4 pedestrians (21 windows) and training splits of another file."""
    rng = np.random.default_rng(0)

    def walk(pid, n, f0, x0, y0, th):
        xy = np.array([x0, y0]) + np.cumsum(
            0.45 * np.stack([np.cos(th + 0.02 * np.arange(n)), np.sin(th + 0.02 * np.arange(n))], 1), 0
        )
        xy += rng.normal(0, 0.02, xy.shape)
        return [f"{10 * (f0 + k)}\t{pid}\t{xy[k, 0]:.4f}\t{xy[k, 1]:.4f}" for k in range(n)]

    rows = (
        walk(1, 24, 0, 0, 0, 0.3) + walk(2, 22, 5, 3, 1, 2.0) + walk(3, 25, 2, -2, 4, -1.0) + walk(4, 26, 9, 1, -3, 1.0)
    )
    (tmp_path / "biwi_hotel.txt").write_text("\n".join(rows) + "\n")
    for split in ("train", "val"):
        (tmp_path / split).mkdir()
        tr = walk(1, 40, 0, 0, 0, 0.1) + walk(2, 35, 3, 2, 2, 1.5) + walk(3, 30, 1, -1, 1, 3.0)
        (tmp_path / split / f"biwi_eth_{split}.txt").write_text("\n".join(tr) + "\n")
    return tmp_path


def _run(data, table, **kw):
    chunk = kw.pop("chunk_size", 8)
    st = BenchmarkConfig(n_samples=48, best_of=20, coverage_draws=12, chunk_size=chunk)
    return run_benchmark(data, None, ["hotel"], ["pf", "cv"], "thesis", settings=st, progress=False, table=table, **kw)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return _scene_dir(tmp_path_factory.mktemp("ethucy"))


def test_sharded_runs_give_the_in_process_numbers(scene, small_table, tmp_path):
    pytest.importorskip("distributed")
    ref = _run(scene, small_table, chunk_size=21)
    assert ref["scenes"]["hotel"]["n_windows"] == 21 and ref["timing"]["chunks"] == 1
    two = _run(scene, small_table, workers=2, chunk_size=4)
    assert two["executor"]["workers"] == 2 and two["timing"]["chunks"] == 6
    assert two["scenes"]["hotel"]["methods"] == ref["scenes"]["hotel"]["methods"]
    # one worker that is killed while scoring its first chunk: that chunk is run again
    marker = tmp_path / "died"
    one = _run(scene, small_table, workers=1, chunk_size=5, chunk_fn=DieOnce(score_chunk, marker))
    assert marker.is_file(), "the worker was not killed"
    assert one["scenes"]["hotel"]["methods"] == ref["scenes"]["hotel"]["methods"]


def test_without_dask_workers_says_how_to_install(scene, small_table, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)
    monkeypatch.delitem(sys.modules, "dask.distributed", raising=False)
    with pytest.raises(DaskUnavailable, match=r"pip install 'navintent_torch\[distributed\]'"):
        _run(scene, small_table, workers=2)
    assert _run(scene, small_table)["scenes"]["hotel"]["n_windows"] == 21  # in-process needs no Dask
