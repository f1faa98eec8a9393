"""Tests of the ETH/UCY loader on small files written here, and a sanity check
on the real scenes when /work/shared/data is present."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from navintent_torch.data import DataError, load_dataset, load_eth_ucy
from navintent_torch.model.dynamics import V_MAX, wrap_angle
from navintent_torch.testing import reintegrate

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "eth_ucy"


def rows_for(pid, frames, x0, y0, vx, vy, fmt="{f}\t{p}\t{x}\t{y}"):
    """Rows of a pedestrian walking at constant velocity (m/s); frame f at time f * 0.04 s."""
    out = []
    for f in frames:
        t = (f - frames[0]) * 0.04
        out.append(fmt.format(f=f, p=pid, x=round(x0 + vx * t, 6), y=round(y0 + vy * t, 6)))
    return out


def test_two_pedestrians_with_a_missing_frame(tmp_path):
    frames_a = [float(f) for f in range(780, 1000, 10)]  # 22 frames, written as 780.0
    frames_b = [f for f in range(800, 1100, 10) if f != 900]  # frame 900 missing: split
    lines = rows_for("1.0", frames_a, 0.0, 0.0, 1.0, 0.0) + rows_for(
        2, frames_b, 5.0, 5.0, 0.0, -1.2, fmt="{f}   {p} {x}  {y}"
    )  # spaces, not tabs
    lines.sort(key=lambda r: float(r.split()[0]))  # interleaved by frame, as in the real files
    f = tmp_path / "scene.txt"
    f.write_text("\n".join(lines) + "\n")
    res = load_eth_ucy(f)
    names = [t.name for t in res.tracks]
    assert names == ["scene.txt:ped1", "scene.txt:ped2.0", "scene.txt:ped2.1"]
    assert res.stats["pedestrians"] == 2 and res.stats["gaps_split"] == 1 and res.stats["rows"] == len(lines)
    a, b0, b1 = res.tracks
    assert a.h == 0.4 and a.source == "eth-ucy" and a.recording == "scene.txt"
    assert len(a) == 22 and len(b0) == 10 and len(b1) == 19  # 800..890 | 910..1090
    torch.testing.assert_close(a.times, torch.tensor(frames_a, dtype=torch.float64) * 0.04, atol=1e-9, rtol=0)
    assert b0.times[-1] == pytest.approx(890 * 0.04) and b1.times[0] == pytest.approx(910 * 0.04)
    # a straight walk at 1 m/s east and 1.2 m/s south
    torch.testing.assert_close(a.states[:, 3], torch.ones(22, dtype=torch.float64), atol=0.02, rtol=0)
    assert wrap_angle(a.states[:, 2]).abs().max() < 0.02
    assert wrap_angle(b1.states[:, 2] + math.pi / 2).abs().max() < 0.02
    torch.testing.assert_close(b1.states[:, 3], torch.full((19,), 1.2, dtype=torch.float64), atol=0.02, rtol=0)
    x_true = (a.times - a.times[0]) * 1.0
    assert (a.states[:, 0] - x_true).abs().max() < 0.01
    # the measured positions are the annotated rows themselves (they fall on the steps)
    torch.testing.assert_close(a.measured, torch.stack([x_true, torch.zeros_like(x_true)], -1), atol=1e-12, rtol=0)
    assert all(bool(torch.isfinite(t.measured).all()) for t in res.tracks)
    assert all(t.heading_reliable.all() for t in res.tracks)
    for tr in res.tracks:
        back = reintegrate(tr)
        assert wrap_angle(back[:, 2] - tr.states[:, 2]).abs().max() < 1e-9
        assert (back[:, 3] - tr.states[:, 3]).abs().max() < 1e-9
        assert tr.meta["position_residual_rms"] < 0.01
    # row order does not matter
    f2 = tmp_path / "shuffled.txt"
    f2.write_text("\n".join(reversed(lines)) + "\n")
    res2 = load_eth_ucy(f2)
    for x, y in zip(res.tracks, res2.tracks):
        torch.testing.assert_close(x.states, y.states)


def test_standing_pedestrian_and_single_frame(tmp_path):
    lines = rows_for(1, list(range(0, 200, 10)), 1.0, 2.0, 0.0, 0.0)  # stands still
    lines += ["60\t2\t3.0\t3.0"]  # seen in one frame only: dropped, counted
    lines += rows_for(3, list(range(0, 100, 10)), 0.0, 0.0, 0.0, 0.0) + rows_for(
        3, list(range(100, 200, 10)), 0.0, 0.0, -1.0, 0.0
    )  # stands 3.6 s, then walks west
    f = tmp_path / "s.txt"
    f.write_text("\n".join(sorted(lines, key=lambda r: int(r.split()[0]))) + "\n")
    res = load_eth_ucy(f)
    assert [t.name for t in res.tracks] == ["s.txt:ped1", "s.txt:ped3"] and res.stats["dropped_short"] == 1
    stand, late = res.tracks
    assert not stand.heading_reliable.any()
    assert (stand.states[:, 2] == 0).all() and (stand.controls[:, 0] == 0).all()  # never walks: heading 0
    assert torch.allclose(stand.heading_std, torch.full_like(stand.heading_std, math.pi / math.sqrt(3)))
    rel = late.heading_reliable
    assert not rel[:8].any() and rel[-5:].all()
    first = int(rel.to(torch.int8).argmax())
    assert (late.states[:first, 2] == late.states[first, 2]).all()  # the first reliable heading, held back
    assert wrap_angle(late.states[first:, 2] - math.pi).abs().max() < 0.2


@pytest.mark.parametrize(
    "text, match",
    [
        ("frame\tped\tx\ty\n10\t1\t0\t0\n20\t1\t1\t0\n", r"bad\.txt:1: .*header"),
        ("10\t1\t0\t0\n20\t1\tx1\t0\n", r"bad\.txt:2: non-numeric field 'x1'"),
        ("10\t1\t0\t0\n", r"only one row"),
        ("", r"empty file"),
        ("10\t1\t0\t0\n20\t1\t1\n", r"bad\.txt:2: 3 fields"),
        ("10\t1\t0\t0\n20\t1\t1\t0\n10\t1\t0.5\t0\n", r"bad\.txt:3: pedestrian 1 appears twice in frame 10"),
        ("10\t1\t0\t0\n10\t2\t1\t0\n", r"no pedestrian track spans 2 steps"),
    ],
)
def test_bad_file_raises(tmp_path, text, match):
    f = tmp_path / "bad.txt"
    f.write_text(text)
    with pytest.raises(DataError, match=match):
        load_eth_ucy(f)


def test_directory_with_good_and_bad_file(tmp_path):
    (tmp_path / "good.txt").write_text("\n".join(rows_for(1, list(range(0, 100, 10)), 0, 0, 1.0, 0.5)) + "\n")
    (tmp_path / "bad.txt").write_text("0\t1\t0\t0\n0\t1\t1\t1\n")
    (tmp_path / "readme.md").write_text("not a data file")
    res = load_eth_ucy(tmp_path)
    assert [t.name for t in res.tracks] == ["good.txt:ped1"]
    assert res.stats["files_read"] == 1 and res.stats["files_skipped"] == 1
    assert res.skipped[0][0].endswith("bad.txt") and "appears twice" in res.skipped[0][1]
    assert len(load_dataset("eth-ucy", tmp_path).tracks) == 1


@pytest.mark.skipif(not (DATA / "biwi_hotel.txt").is_file(), reason=f"real ETH/UCY data not found at {DATA}")
def test_real_scenes_sanity():
    res = load_eth_ucy(DATA)  # the 7 whole scenes, not train/ and val/
    assert res.stats["files_read"] == 7 and res.skipped == []
    assert res.stats["pedestrians"] > 1000 and len(res.tracks) >= res.stats["pedestrians"] - res.stats["dropped_short"]
    assert all(t.h == 0.4 for t in res.tracks)
    for t in res.tracks[::50]:
        frames = t.times / 0.04
        assert (frames - frames.round()).abs().max() < 1e-6  # the grid falls on annotated frames
    v = torch.cat([t.states[:, 3] for t in res.tracks])
    assert v.max() <= V_MAX
    hotel = [t for t in res.tracks if t.recording == "biwi_hotel.txt"]
    vh = torch.cat([t.states[:, 3] for t in hotel])
    assert 0.5 < float(vh[vh > 0.3].median()) < 1.8  # walking speeds
    assert res.stats["clip_counts"]["v"] == sum(t.clip_counts["v"] for t in res.tracks)


def test_causal_load_ignores_later_frames(tmp_path):
    frames = list(range(0, 400, 10))  # 40 frames, 16 s
    lines = rows_for(1, frames, 0.0, 0.0, 1.0, 0.5) + rows_for(2, frames[5:], 3.0, 1.0, -0.8, 0.0)
    f = tmp_path / "a.txt"
    f.write_text("\n".join(lines) + "\n")
    # pedestrian 1 turns after frame 200; pedestrian 2 is unchanged
    moved = (
        rows_for(1, frames[:21], 0.0, 0.0, 1.0, 0.5)
        + rows_for(1, frames[21:], 8.0, 4.0, 0.0, -1.0)
        + rows_for(2, frames[5:], 3.0, 1.0, -0.8, 0.0)
    )
    f2 = tmp_path / "b.txt"
    f2.write_text("\n".join(moved) + "\n")
    c, c2 = load_eth_ucy(f, causal=True), load_eth_ucy(f2, causal=True)
    s, s2 = load_eth_ucy(f), load_eth_ucy(f2)
    assert [t.name for t in c.tracks] == [t.name for t in s.tracks] == ["a.txt:ped1", "a.txt:ped2"]
    for x, y in zip(c.tracks, s.tracks):
        assert len(x) == len(y) and torch.equal(x.times, y.times)
    n = 21  # states at frames 0..200
    torch.testing.assert_close(c.tracks[0].states[:n], c2.tracks[0].states[:n], atol=1e-12, rtol=0)
    torch.testing.assert_close(c.tracks[0].controls[: n - 1], c2.tracks[0].controls[: n - 1], atol=1e-12, rtol=0)
    assert (c.tracks[0].states[n:] - c2.tracks[0].states[n:]).abs().max() > 0.1
    assert (s.tracks[0].states[:n] - s2.tracks[0].states[:n]).abs().max() > 1e-3  # the smoother looks ahead
    torch.testing.assert_close(c.tracks[1].states, c2.tracks[1].states, atol=1e-12, rtol=0)
    # after the start-up (velocity unknown at the first frame), the causal straight walk is right
    tr = c.tracks[0]
    assert tr.states[0, 3] == 0 and not tr.heading_reliable[0]
    assert (tr.states[5:n, 3] - math.hypot(1.0, 0.5)).abs().max() < 0.02
    assert wrap_angle(tr.states[5:n, 2] - math.atan2(0.5, 1.0)).abs().max() < 0.02
