"""Tests of navintent_torch.data.tracks: the Track container, padding, the
time split, track files and data-file discovery."""

from __future__ import annotations

import math

import pytest
import torch

from navintent_torch.data import (
    DataError,
    Track,
    load_tracks,
    pad_tracks,
    resolve_files,
    save_tracks,
    split_tracks_by_time,
)
from navintent_torch.model.dynamics import step


def make_track(T=5, t0=0.0, h=0.2, name="t", recording="rec", omega=0.5, a=0.25, clip_every=None):
    """A hand-made track that follows the Euler dynamics from (0, 0, 0, 0.5)."""
    s = [torch.tensor([0.0, 0.0, 0.0, 0.5], dtype=torch.float64)]
    u = torch.tensor([[omega, a]], dtype=torch.float64).repeat(T - 1, 1)
    for k in range(T - 1):
        s.append(step(s[-1], u[k], h))
    states = torch.stack(s)
    cc = torch.zeros(T - 1, 2, dtype=torch.bool)
    if clip_every:
        cc[::clip_every, 0] = True
    sc = torch.zeros(T, dtype=torch.bool)
    return Track(
        states=states,
        controls=u,
        times=t0 + h * torch.arange(T, dtype=torch.float64),
        h=h,
        heading_reliable=torch.ones(T, dtype=torch.bool),
        heading_std=torch.full((T,), 0.1, dtype=torch.float64),
        name=name,
        source="test",
        clip_counts={"omega": int(cc[:, 0].sum()), "a": 0, "v": 0},
        recording=recording,
        control_clipped=cc,
        speed_clipped=sc,
        meta={"k": 1.5},
    )


def test_track_validation():
    tr = make_track()
    assert len(tr) == 5 and math.isclose(tr.duration, 0.8)
    kw = {
        k: getattr(tr, k)
        for k in ("states", "controls", "times", "h", "heading_reliable", "heading_std", "name", "source")
    }
    with pytest.raises(DataError, match="controls must have shape"):
        Track(**{**kw, "controls": tr.controls[:-1]})
    with pytest.raises(DataError, match="spaced by h"):
        Track(**{**kw, "times": tr.times * 1.1})
    bad = tr.controls.clone()
    bad[1, 0] = 1.6
    with pytest.raises(DataError, match="controls exceed"):
        Track(**{**kw, "controls": bad})
    bad = tr.states.clone()
    bad[2, 3] = 2.5
    with pytest.raises(DataError, match="speeds"):
        Track(**{**kw, "states": bad})
    bad = tr.states.clone()
    bad[2, 0] = float("nan")
    with pytest.raises(DataError, match="NaN"):
        Track(**{**kw, "states": bad})
    with pytest.raises(DataError, match="heading_reliable"):
        Track(**{**kw, "heading_reliable": torch.ones(5)})


def test_pad_tracks():
    a, b, c = make_track(3), make_track(6), make_track(1)
    states, controls, mask, lengths = pad_tracks([a, b, c])
    assert states.shape == (3, 6, 4) and controls.shape == (3, 5, 2) and mask.shape == (3, 6)
    assert lengths.tolist() == [3, 6, 1]
    assert mask.sum(1).tolist() == [3, 6, 1]
    torch.testing.assert_close(states[0, :3], a.states)
    torch.testing.assert_close(states[1], b.states)
    torch.testing.assert_close(controls[0, :2], a.controls)
    assert (controls[0, 2:] == 0).all() and (controls[2] == 0).all()
    torch.testing.assert_close(states[0, 3:], a.states[-1].expand(3, 4))  # padding repeats the last state
    with pytest.raises(DataError, match="different time steps"):
        pad_tracks([a, make_track(3, h=0.4)])
    with pytest.raises(DataError, match="at least one"):
        pad_tracks([])


def test_split_by_time():
    # recording "r1" spans 0..2 s: cut at 0.75 * 2 = 1.5 s
    before = make_track(4, t0=0.0, name="before", recording="r1")  # 0 .. 0.6
    straddle = make_track(8, t0=0.6, name="mid", recording="r1", clip_every=2)  # 0.6 .. 2.0
    # recording "r2" spans 10..11 s: cut at 10.75 s
    other = make_track(6, t0=10.0, name="other", recording="r2")  # 10 .. 11
    train, test = split_tracks_by_time([before, straddle, other], 0.75)
    names_train = [t.name for t in train]
    names_test = [t.name for t in test]
    assert names_train == ["before", "mid@train", "other@train"]
    assert names_test == ["mid@test", "other@test"]
    mid_tr, mid_te = train[1], test[0]
    # times <= 1.5 s: 0.6, 0.8, 1.0, 1.2, 1.4 (5 states); the rest: 1.6 .. 2.0
    assert len(mid_tr) == 5 and len(mid_te) == 3
    assert mid_tr.times.max() <= 1.5 and mid_te.times.min() > 1.5
    torch.testing.assert_close(mid_tr.states, straddle.states[:5])
    torch.testing.assert_close(mid_te.controls, straddle.controls[5:])
    # clips recomputed from the masks: clipped controls 0, 2, 4, 6 -> 0, 2 in the train part, 6 in
    # the test part, 4 (across the cut) dropped
    assert mid_tr.clip_counts["omega"] == 2 and mid_te.clip_counts["omega"] == 1
    assert len(train[2]) == 4 and len(test[1]) == 2  # r2: 10.0 .. 10.6 | 10.8, 11.0
    # a part of one state is dropped with min_steps=2
    tr2, te2 = split_tracks_by_time([make_track(6, t0=0.0, recording="x"), make_track(2, t0=0.2, recording="x")], 0.95)
    assert sum(len(t) for t in tr2) + sum(len(t) for t in te2) == 6 + 2 - 1
    with pytest.raises(ValueError, match="fraction"):
        split_tracks_by_time([before], 1.0)


def test_save_load_roundtrip(tmp_path):
    tracks = [make_track(4, name="a", clip_every=2), make_track(7, t0=3.0, name="b")]
    p = tmp_path / "sub" / "tracks.pt"
    save_tracks(p, tracks)
    back = load_tracks(p)
    assert [t.name for t in back] == ["a", "b"]
    for x, y in zip(tracks, back):
        for k in ("states", "controls", "times", "heading_reliable", "heading_std", "control_clipped", "speed_clipped"):
            assert torch.equal(getattr(x, k), getattr(y, k)), k
        assert (x.h, x.source, x.recording, x.clip_counts, x.meta) == (
            y.h,
            y.source,
            y.recording,
            y.clip_counts,
            y.meta,
        )


def test_load_tracks_errors(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        load_tracks(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(DataError, match="cannot read"):
        load_tracks(junk)
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else", "version": 1}, other)
    with pytest.raises(DataError, match="not a navintent track file"):
        load_tracks(other)
    old = tmp_path / "old.pt"
    torch.save({"format": "navintent-tracks", "version": 99, "tracks": []}, old)
    with pytest.raises(DataError, match="version 99"):
        load_tracks(old)
    bad = make_track(3)
    bad.meta["obj"] = [1, 2]
    with pytest.raises(DataError, match="plain values"):
        save_tracks(tmp_path / "x.pt", [bad])


def test_resolve_files(tmp_path):
    for n in ("a_translation.csv", "a_orientation.csv", "b.csv", "c.txt", "d.txt"):
        (tmp_path / n).write_text("1,2,3,4\n")
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "e.txt").write_text("x")
    files, explicit = resolve_files(tmp_path, "sfu-store-nav")
    assert [f.name for f in files] == ["a_translation.csv", "b.csv"] and not explicit
    files, _ = resolve_files(tmp_path, "eth-ucy")
    assert [f.name for f in files] == ["c.txt", "d.txt"]
    files, explicit = resolve_files(tmp_path / "a_orientation.csv", "sfu-store-nav")
    assert explicit and files[0].name == "a_orientation.csv"  # an explicit file is taken as is
    with pytest.raises(DataError, match="does not exist"):
        resolve_files(tmp_path / "nope", "eth-ucy")
    with pytest.raises(DataError, match="holds no eth-ucy files"):
        resolve_files(_empty(tmp_path), "eth-ucy")
    with pytest.raises(DataError, match="unknown data set"):
        resolve_files(tmp_path, "kitti")


def _empty(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_measured_positions_are_checked_sliced_padded_and_saved(tmp_path):
    from navintent_torch.data import pad_measured

    tr = make_track(T=5)
    m = tr.states[:, :2] + 0.01
    m[2] = math.nan
    kw = {
        k: getattr(tr, k)
        for k in ("states", "controls", "times", "h", "heading_reliable", "heading_std", "name", "source")
    }
    t = Track(**kw, measured=m)
    s = t.slice(1, 4)
    torch.testing.assert_close(s.measured, m[1:4], equal_nan=True, atol=0, rtol=0)
    assert bool(torch.isnan(s.measured[1]).all())
    half = m.clone()
    half[0, 1] = math.nan
    for bad, msg in ((m[:4], "shape"), (half, "one coordinate"), (torch.full_like(m, math.inf), "inf")):
        with pytest.raises(DataError, match=msg):
            Track(**kw, measured=bad)
    pm = pad_measured([t, make_track(T=3)])  # a track without them: all NaN; padding NaN
    assert pm.shape == (2, 5, 2) and bool(torch.isnan(pm[1]).all())
    torch.testing.assert_close(pm[0], m, equal_nan=True, atol=0, rtol=0)
    assert pad_measured([make_track()]) is None
    save_tracks(tmp_path / "t.pt", [t, make_track()])
    back = load_tracks(tmp_path / "t.pt")
    torch.testing.assert_close(back[0].measured, m, equal_nan=True, atol=0, rtol=0)
    assert back[1].measured is None
