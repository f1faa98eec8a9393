"""The benchmark's scenes, files and windows: against an independent count of Social-GAN's loader
rule, on small hand-made files and on the real scenes where the data is present."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch

from navintent_torch.data.tracks import DataError
from navintent_torch.evaluation.benchmark.protocol import (
    SCENES,
    BenchmarkProtocol,
    concat_windows,
    make_windows,
    plan_scenes,
)

DATA = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "eth_ucy"
needs_data = pytest.mark.skipif(
    not (DATA / "biwi_hotel.txt").is_file(), reason=f"real ETH/UCY data not found at {DATA}"
)


def _sgan_count(path: Path, seq_len: int = 20) -> tuple[int, int]:
    """Pedestrian-windows by Social-GAN's loader rule, written out with plain loops: windows of
    ``seq_len`` consecutive *annotated frames of the file*, stride 1; a pedestrian counts when
    present from the window's first to its last frame. Returns (all, in sequences of >= 2)."""
    rows = [tuple(float(v) for v in ln.split()) for ln in path.read_text().splitlines() if ln.strip()]
    frames = sorted({r[0] for r in rows})
    index = {f: i for i, f in enumerate(frames)}
    present = defaultdict(set)
    for f, p, _, _ in rows:
        present[index[f]].add(p)
    total = two = 0
    for s in range(len(frames) - seq_len + 1):
        peds = set().union(*(present[s + k] for k in range(seq_len)))
        n = sum(1 for p in peds if all(p in present[s + k] for k in range(seq_len)))
        total += n
        two += n if n > 1 else 0
    return total, two


def _write(path: Path, rows):
    path.write_text("\n".join("\t".join(f"{v}" for v in r) for r in rows) + "\n")
    return path


def test_windows_of_a_small_file(tmp_path):
    rows = []
    for k in range(25):  # pedestrian 1: 25 consecutive frames -> 6 windows
        rows.append((10.0 * k, 1, 0.1 * k, 0.0))
    for k in list(range(21)) + list(range(22, 44)):  # pedestrian 2: a missing frame cuts 21 + 22 -> 2 + 3
        rows.append((10.0 * k, 2, 0.0, 0.2 * k))
    for k in range(19):  # pedestrian 3: too short
        rows.append((10.0 * k, 3, 5.0, 5.0))
    rng = np.random.default_rng(0)
    rows = [rows[i] for i in rng.permutation(len(rows))]  # row order does not matter
    w = make_windows(_write(tmp_path / "a.txt", rows))
    assert len(w) == 6 + 2 + 3
    assert w.stats["gaps_split"] == 1
    names = w.names()
    assert names[0] == "a.txt:ped1@0" and names[5] == "a.txt:ped1@50"
    assert names[6] == "a.txt:ped2.0@0" and names[8] == "a.txt:ped2.1@220"
    # positions are the raw rows: window 2 of pedestrian 1 starts at frame 20
    torch.testing.assert_close(w.xy[2, :, 0], 0.1 * torch.arange(2, 22, dtype=torch.float64))
    assert w.observed.shape == (11, 8, 2) and w.future.shape == (11, 12, 2)
    # a step that is not the annotation step also cuts (frames 6 apart here)
    odd = [(6.0 * k, 1, 0.1 * k, 0.0) for k in range(30)] + [(0.0, 2, 0, 0)]
    with pytest.raises(DataError, match="no pedestrian"):
        make_windows(_write(tmp_path / "b.txt", odd))


def test_seeds_depend_on_the_window_only(tmp_path):
    rows = [(10.0 * k, 1, 0.1 * k, 0.0) for k in range(22)] + [(10.0 * k, 7, 1.0, 0.1 * k) for k in range(30)]
    a = make_windows(_write(tmp_path / "x.txt", rows))
    b = make_windows([_write(tmp_path / "other.txt", rows), tmp_path / "x.txt"])
    # the windows of x.txt have the same seeds whatever else is loaded with them
    xb = b.index(b.file_index == 1)
    assert torch.equal(xb.seeds, a.seeds)
    assert len(set(a.seeds.tolist())) == len(a)  # distinct per window
    assert not set(a.seeds.tolist()) & set(b.index(b.file_index == 0).seeds.tolist())  # file name is in the key
    c = make_windows(tmp_path / "x.txt", seed=1)
    assert not torch.equal(c.seeds, a.seeds)
    both = concat_windows([a, c])
    assert len(both) == 2 * len(a) and both.files == ("x.txt", "x.txt")


def test_plan_scenes(tmp_path):
    for stem in (
        "biwi_eth",
        "biwi_hotel",
        "students001",
        "students003",
        "crowds_zara01",
        "uni_examples",
        "crowds_zara03",
    ):
        (tmp_path / f"{stem}.txt").write_text("0\t1\t0\t0\n")
        for split in ("train", "val"):
            (tmp_path / split).mkdir(exist_ok=True)
            (tmp_path / split / f"{stem}_{split}.txt").write_text("0\t1\t0\t0\n")
    plans, skipped = plan_scenes(tmp_path)
    assert [p.scene for p in plans] == ["eth", "hotel", "univ", "zara1"]
    assert skipped == [("zara2", f"crowds_zara02.txt not found in {tmp_path}")]
    univ = plans[2]
    assert [p.name for p in univ.test_files] == ["students001.txt", "students003.txt"]
    names = {p.name for p in univ.train_files}
    assert "students001_train.txt" not in names and "students003_val.txt" not in names
    assert {"uni_examples_train.txt", "uni_examples_val.txt", "crowds_zara03_train.txt", "biwi_eth_val.txt"} <= names
    assert len(univ.train_files) == 2 * 5  # eth, hotel, zara1, uni_examples, zara03
    assert set(univ.missing_train) == {"train/crowds_zara02_train.txt", "val/crowds_zara02_val.txt"}
    with pytest.raises(DataError, match="unknown scene"):
        plan_scenes(tmp_path, ["eth", "zara9"])
    with pytest.raises(DataError, match="not a folder"):
        plan_scenes(tmp_path / "nope")
    assert set(SCENES) == {"eth", "hotel", "univ", "zara1", "zara2"}


def test_protocol_checks():
    with pytest.raises(ValueError, match="n_obs"):
        BenchmarkProtocol(n_obs=1)
    with pytest.raises(ValueError, match="stride"):
        BenchmarkProtocol(stride=0)
    assert BenchmarkProtocol().window_len == 20


@needs_data
@pytest.mark.parametrize("stem,n", [("biwi_eth", 364), ("biwi_hotel", 1197), ("crowds_zara01", 2356)])
def test_real_window_counts_match_the_sgan_rule(stem, n):
    path = DATA / f"{stem}.txt"
    w = make_windows(path)
    total, _ = _sgan_count(path)
    assert len(w) == total == n


@needs_data
def test_univ_window_count():
    w = make_windows([DATA / "students001.txt", DATA / "students003.txt"])
    assert len(w) == 24334
