"""Tests of navintent_torch.data.load_paired / check_paired: causal (observed)
and smoothed (ground-truth) loads of the same file pair track by track, and
mismatches are caught; plus the causal-vs-smoothed gap on the real data when
/work/shared/data is present."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

import navintent_torch.data as nd
from navintent_torch.data import DataError, LoadResult, check_paired, load_eth_ucy, load_paired
from navintent_torch.model.dynamics import wrap_angle

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def scene(tmp_path):
    """Three pedestrians, one cut by a missing frame: 4 tracks of 23, 9, 10 and 30 states."""
    rows = []
    for pid, frames, (x0, y0, vx, vy) in [
        (1, range(0, 230, 10), (0, 0, 1.0, 0.2)),
        (2, [f for f in range(100, 300, 10) if f != 190], (5, 5, 0, -1.1)),
        (3, range(50, 350, 10), (2, -2, -0.6, 0.6)),
    ]:
        for f in frames:
            t = (f - frames[0]) * 0.04
            rows.append(f"{f}\t{pid}\t{x0 + vx * t + 0.01 * ((f * 7919) % 13 - 6):.4f}\t{y0 + vy * t:.4f}")
    p = tmp_path / "scene.txt"
    p.write_text("\n".join(rows) + "\n")
    return p


def test_load_paired_pairs_and_equals_the_two_loads(tmp_path):
    f = scene(tmp_path)
    obs, truth = load_paired("ETH_UCY", f)
    assert (
        [t.name for t in obs.tracks]
        == [t.name for t in truth.tracks]
        == ["scene.txt:ped1", "scene.txt:ped2.0", "scene.txt:ped2.1", "scene.txt:ped3"]
    )
    assert [len(t) for t in obs.tracks] == [23, 9, 10, 30]
    ref_truth, ref_obs = load_eth_ucy(f), load_eth_ucy(f, causal=True)
    for got, ref in ((obs, ref_obs), (truth, ref_truth)):
        for x, y in zip(got.tracks, ref.tracks):
            assert torch.equal(x.states, y.states) and torch.equal(x.controls, y.controls)
    for o, t in zip(obs.tracks, truth.tracks):
        assert torch.equal(o.times, t.times)
        assert o.meta["estimate"] == "causal" and t.meta["estimate"] == "smoothed"
        assert not torch.equal(o.states, t.states)
    # loader arguments reach both loads
    obs2, truth2 = load_paired("eth-ucy", f, min_steps=15)
    assert [t.name for t in obs2.tracks] == [t.name for t in truth2.tracks] == ["scene.txt:ped1", "scene.txt:ped3"]
    with pytest.raises(TypeError, match="causal"):
        load_paired("eth-ucy", f, causal=True)
    with pytest.raises(DataError, match="unknown data set"):
        load_paired("kitti", f)


def renamed(t, name):
    return dataclasses.replace(t, name=name)


@pytest.mark.parametrize(
    "break_it, match",
    [
        (lambda ts: ts[:-1], "3 observed tracks, 4 ground-truth"),
        (lambda ts: [ts[1], ts[0]] + ts[2:], "track 0 is 'scene.txt:ped2.0'"),
        (lambda ts: ts[:3] + [renamed(ts[3], "scene.txt:ped9")], "track 3 is 'scene.txt:ped9'"),
        (lambda ts: ts[:3] + [ts[3].slice(0, 29)], "29 states .* but 30"),
        (lambda ts: ts[:3] + [dataclasses.replace(ts[3], times=ts[3].times + 1e-6)], "times differ by up to 1e-06"),
        (lambda ts: ts[:3] + [dataclasses.replace(ts[3], recording="other.txt")], "recording 'other.txt'"),
        (
            lambda ts: ts[:3] + [dataclasses.replace(ts[3], meta={**ts[3].meta, "estimate": "smoothed"})],
            "observed track 'scene.txt:ped3' holds 'smoothed'",
        ),
    ],
)
def test_check_paired_catches_mismatches(tmp_path, break_it, match):
    obs, truth = load_paired("eth-ucy", scene(tmp_path))
    check_paired(obs, truth)  # fine as loaded
    bad = LoadResult(tracks=break_it(list(obs.tracks)), skipped=obs.skipped, stats=obs.stats)
    with pytest.raises(DataError, match=match):
        check_paired(bad, truth)
    with pytest.raises(DataError):
        check_paired(truth, obs)  # roles swapped: the estimates say so


def test_load_paired_raises_when_the_loads_disagree(tmp_path, monkeypatch):
    f = scene(tmp_path)
    real = nd._LOADERS["eth-ucy"]

    def drifting(path, causal=False, **kw):  # a loader whose causal grid is shifted by 2 ms
        res = real(path, causal=causal, **kw)
        if causal:
            res.tracks = [dataclasses.replace(t, times=t.times + 0.002) for t in res.tracks]
        return res

    monkeypatch.setitem(nd._LOADERS, "eth-ucy", drifting)
    with pytest.raises(DataError, match="times differ"):
        load_paired("eth-ucy", f)


def rms_gap(obs, truth):
    """RMS causal-minus-smoothed position (m), heading on steps reliable in both (rad), speed (m/s),
    over states 5 onwards of each track (after the causal start-up)."""
    a = torch.cat([t.states[5:] for t in obs.tracks])
    b = torch.cat([t.states[5:] for t in truth.tracks])
    rel = torch.cat([o.heading_reliable[5:] & t.heading_reliable[5:] for o, t in zip(obs.tracks, truth.tracks)])
    pos = (a[:, :2] - b[:, :2]).norm(dim=-1).pow(2).mean().sqrt()
    head = wrap_angle(a[rel, 2] - b[rel, 2]).pow(2).mean().sqrt()
    speed = (a[:, 3] - b[:, 3]).pow(2).mean().sqrt()
    return float(pos), float(head), float(speed)


@pytest.mark.skipif(
    not (DATA / "eth_ucy" / "crowds_zara01.txt").is_file(), reason=f"real ETH/UCY data not found at {DATA / 'eth_ucy'}"
)
def test_real_eth_ucy_scene_pairs():
    obs, truth = load_paired("eth-ucy", DATA / "eth_ucy" / "crowds_zara01.txt")
    assert len(obs.tracks) == len(truth.tracks) > 100
    pos, head, speed = rms_gap(obs, truth)
    # measured 0.011 m, 0.094 rad, 0.047 m/s: the causal filter is close to the smoother but not equal
    assert 0.002 < pos < 0.03 and 0.02 < head < 0.25 and 0.01 < speed < 0.1


@pytest.mark.skipif(
    not (DATA / "sfu_store_nav" / "vicon_hat_3_hat_3_translation.csv").is_file(),
    reason=f"real SFU-Store-Nav data not found at {DATA / 'sfu_store_nav'}",
)
def test_real_sfu_recording_pairs():
    obs, truth = load_paired("sfu-store-nav", DATA / "sfu_store_nav" / "vicon_hat_3_hat_3_translation.csv")
    assert [t.name for t in obs.tracks] == [t.name for t in truth.tracks] and len(obs.tracks) >= 1
    pos, head, speed = rms_gap(obs, truth)
    # measured 0.043 m, 0.74 rad, 0.149 m/s: slow browsing with a swaying head marker, whose sway the
    # forward filter cannot average out as the smoother does
    assert 0.01 < pos < 0.1 and 0.2 < head < 1.2 and 0.05 < speed < 0.3
