"""Tests of the SFU-Store-Nav loader on small Vicon-like files written here,
and a sanity check on the real recording when /work/shared/data is present."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from navintent_torch.data import DataError, load_dataset, load_sfu_store_nav
from navintent_torch.data.smoothing import UNRELIABLE_HEADING_STD
from navintent_torch.model.dynamics import V_MAX, wrap_angle
from navintent_torch.testing import reintegrate

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "sfu_store_nav"
T0 = 1575583725.0  # Unix time of the first sample


def speed_profile(t):
    """Stand until 3 s, speed up at 0.8 m/s^2 to 1 m/s, walk, slow down from 6 s, stand from 7.25 s."""
    return np.clip(np.minimum(0.8 * (t - 3.0), 1.0 - 0.8 * (t - 6.0)), 0.0, 1.0)


def walk_samples(duration=9.0, phi=0.6, seed=0, noise=0.002, dt_range=(0.004, 0.013)):
    """Irregular samples (about 116 Hz) of a straight walk at heading phi: times (s from 0) and xy (m)."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(*dt_range, size=int(duration / dt_range[0]) + 10))
    t = np.r_[0.0, t[t < duration]]
    fine = np.linspace(0, duration, 90001)
    dist = np.cumsum(np.r_[0.0, 0.5 * (speed_profile(fine[1:]) + speed_profile(fine[:-1])) * np.diff(fine)])
    s = np.interp(t, fine, dist)
    xy = np.stack([0.5 + s * math.cos(phi), -1.0 + s * math.sin(phi)], -1) + noise * rng.standard_normal((t.size, 2))
    return t, xy, lambda tq: np.interp(tq, fine, dist)


def write_csv(path, t, xy, z=1.7):
    rows = [f"{float(T0 + ti)!r},{float(x)!r},{float(y)!r},{z}" for ti, (x, y) in zip(t, xy)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_standing_then_walking(tmp_path):
    phi = 0.6
    t, xy, dist = walk_samples(phi=phi)
    res = load_sfu_store_nav(write_csv(tmp_path / "w_translation.csv", t, xy))
    assert len(res.tracks) == 1 and res.skipped == [] and res.stats["files_read"] == 1
    tr = res.tracks[0]
    assert tr.name == "w_translation.csv:seg000" and tr.source == "sfu-store-nav" and tr.h == 0.2
    assert len(tr) == int(t[-1] / 0.2 + 1e-9) + 1
    torch.testing.assert_close(tr.times - T0, 0.2 * torch.arange(len(tr), dtype=torch.float64), atol=1e-6, rtol=0)
    rel_t = (tr.times - T0).numpy()
    # grid positions follow the true path
    s_true = dist(rel_t)
    truth = np.stack([0.5 + s_true * math.cos(phi), -1.0 + s_true * math.sin(phi)], -1)
    assert np.abs(tr.states[:, :2].numpy() - truth).max() < 0.03
    v = tr.states[:, 3].numpy()
    walking = (rel_t > 4.5) & (rel_t < 5.8)
    assert np.abs(v[walking] - 1.0).max() < 0.05
    assert v[rel_t < 2.5].max() < 0.05
    # standing: heading unreliable, held, wide
    rel = tr.heading_reliable.numpy()
    assert not rel[rel_t < 2.8].any() and not rel[rel_t > 7.6].any() and rel[walking].all()
    th = tr.states[:, 2]
    first_rel = int(np.argmax(rel))
    last_rel = len(rel) - 1 - int(np.argmax(rel[::-1]))
    assert torch.all(th[:first_rel] == th[first_rel])  # the leading stand takes the first reliable heading
    assert torch.all(th[last_rel:] == th[last_rel])  # the trailing stand holds the last one
    assert wrap_angle(th[rel_t < 2.5] - phi).abs().max() < 0.05
    assert wrap_angle(th[rel_t > 7.6] - phi).abs().max() < 0.05
    std = tr.heading_std.numpy()
    assert np.allclose(std[~rel], UNRELIABLE_HEADING_STD) and std[walking].max() < 0.1
    # controls reproduce theta and v under the package's dynamics; positions approximately
    back = reintegrate(tr)
    assert wrap_angle(back[:, 2] - th).abs().max() < 1e-9
    assert (back[:, 3] - tr.states[:, 3]).abs().max() < 1e-9
    assert tr.meta["position_residual_rms"] < 0.02
    assert res.stats["position_residual_rms"] == pytest.approx(tr.meta["position_residual_rms"])
    assert tr.clip_counts == {"omega": 0, "a": 0, "v": 0}


def test_gap_splits_segments(tmp_path):
    t, xy, _ = walk_samples()
    keep = (t < 4.5) | (t > 5.5)  # a 1 s tracking gap while walking
    f = write_csv(tmp_path / "g_translation.csv", t[keep], xy[keep])
    res = load_sfu_store_nav(f)
    assert [tr.name for tr in res.tracks] == ["g_translation.csv:seg000", "g_translation.csv:seg001"]
    assert res.stats["gaps_split"] == 1 and res.stats["segments"] == 2
    assert res.tracks[0].times[-1] - T0 < 4.5 and res.tracks[1].times[0] - T0 > 5.5
    assert all(tr.recording == "g_translation.csv" for tr in res.tracks)
    bridged = load_sfu_store_nav(f, max_gap=2.0)
    assert len(bridged.tracks) == 1 and bridged.stats["gaps_split"] == 0
    # the bridged path stays straight and at walking speed through the gap
    tr = bridged.tracks[0]
    in_gap = ((tr.times - T0) > 4.6) & ((tr.times - T0) < 5.4)
    assert (tr.states[in_gap, 3] - 1.0).abs().max() < 0.1


def test_sharp_turn_and_fast_walk_clipping_counted(tmp_path):
    # 1.2 m/s east for 3 s, then north at once (a corner), then a 3 m/s run
    t = np.arange(0, 6, 0.01)
    x = np.where(t < 3, 1.2 * t, 3.6)
    y = np.where(t < 3, 0.0, 1.2 * (t - 3))
    write_csv(tmp_path / "turn.csv", t, np.stack([x, y], -1))
    run = write_csv(tmp_path / "run.csv", t, np.stack([3.0 * t, 0 * t], -1))
    res = load_sfu_store_nav(tmp_path)
    assert res.stats["files_read"] == 2
    by = {tr.recording: tr for tr in res.tracks}
    turn, fast = by["turn.csv"], by["run.csv"]
    assert turn.clip_counts["omega"] > 0
    assert turn.clip_counts["omega"] == int(turn.control_clipped[:, 0].sum())
    assert (turn.controls[:, 0].abs() <= 1.5 + 1e-12).all() and (turn.controls[:, 1].abs() <= 1.0 + 1e-12).all()
    assert fast.clip_counts["v"] > 0.8 * len(fast) and fast.states[:, 3].max() <= V_MAX
    for key in ("omega", "a", "v"):
        assert res.stats["clip_counts"][key] == sum(tr.clip_counts[key] for tr in res.tracks)
    # consistency holds through the clipping too
    for tr in (turn, fast):
        back = reintegrate(tr)
        assert wrap_angle(back[:, 2] - tr.states[:, 2]).abs().max() < 1e-9
        assert (back[:, 3] - tr.states[:, 3]).abs().max() < 1e-9
    assert turn.meta["heading_lag_max"] > 0.1  # the heading lagged behind the corner
    assert run.exists()


GOOD = ["1575583725.00,0.1,0.2,1.8", "1575583725.01,0.1,0.2,1.8", "1575583725.02,0.1,0.2,1.8"]


@pytest.mark.parametrize(
    "lines, match",
    [
        (["time,x,y,z"] + GOOD, r"bad\.csv:1: .*header"),
        (GOOD + ["1575583725.03,abc,0.2,1.8"], r"bad\.csv:4: non-numeric field 'abc'"),
        (GOOD[:2] + ["1575583724.99,0.1,0.2,1.8"], r"bad\.csv:3: time stamp .* earlier"),
        (GOOD[:1], r"only one sample"),
        ([], r"empty file"),
        (GOOD + ["1575583725.03,0.1"], r"bad\.csv:4: 2 fields"),
        (GOOD + ["1575583725.03,nan,0.2,1.8"], r"bad\.csv:4: NaN"),
    ],
)
def test_bad_file_raises(tmp_path, lines, match):
    f = tmp_path / "bad.csv"
    f.write_text("\n".join(lines) + ("\n" if lines else ""))
    with pytest.raises(DataError, match=match):
        load_sfu_store_nav(f)


def test_too_short_and_duplicates(tmp_path):
    f = tmp_path / "short.csv"
    f.write_text("\n".join(GOOD) + "\n")  # 0.02 s: no 0.2 s step
    with pytest.raises(DataError, match="no segment"):
        load_sfu_store_nav(f)
    t, xy, _ = walk_samples(duration=3.0)
    t2 = np.r_[t[:10], t[9], t[10:]]  # a repeated time stamp
    xy2 = np.r_[xy[:10], xy[9:10], xy[10:]]
    res = load_sfu_store_nav(write_csv(tmp_path / "dup.csv", t2, xy2))
    ref = load_sfu_store_nav(write_csv(tmp_path / "ref.csv", t, xy))
    assert res.stats["duplicate_times"] == 1 and ref.stats["duplicate_times"] == 0
    torch.testing.assert_close(res.tracks[0].states, ref.tracks[0].states)


def test_directory_skips_bad_files(tmp_path):
    t, xy, _ = walk_samples(duration=4.0)
    write_csv(tmp_path / "good_translation.csv", t, xy)
    (tmp_path / "bad_translation.csv").write_text("time,x,y,z\n1,2,3,4\n")
    (tmp_path / "good_orientation.csv").write_text("not read\n")  # orientation files are ignored
    (tmp_path / "notes.txt").write_text("not read\n")
    res = load_sfu_store_nav(tmp_path)
    assert res.stats["files_read"] == 1 and res.stats["files_skipped"] == 1
    assert len(res.skipped) == 1
    file, reason = res.skipped[0]
    assert file.endswith("bad_translation.csv") and "header" in reason
    assert all(tr.recording == "good_translation.csv" for tr in res.tracks)
    only_bad = tmp_path / "only_bad"
    only_bad.mkdir()
    (only_bad / "x.csv").write_text("")
    with pytest.raises(DataError, match="no readable data file"):
        load_sfu_store_nav(only_bad)
    via = load_dataset("SFU_store_nav", tmp_path)
    assert len(via.tracks) == len(res.tracks)
    with pytest.raises(DataError, match="unknown data set"):
        load_dataset("kitti", tmp_path)


@pytest.mark.skipif(
    not (DATA / "vicon_hat_3_hat_3_translation.csv").is_file(), reason=f"real SFU-Store-Nav data not found at {DATA}"
)
def test_real_recording_sanity():
    res = load_sfu_store_nav(DATA)
    assert res.stats["files_read"] == 1 and res.skipped == []  # the orientation file is not read
    assert 1 <= len(res.tracks) <= 5
    total = sum(tr.duration for tr in res.tracks)
    assert 170 < total < 181  # 180 s recording, a few gaps
    v = torch.cat([tr.states[:, 3] for tr in res.tracks])
    walking = float((v > 0.3).double().mean())
    assert 0.2 < walking < 0.45  # "about a third of the time faster than 0.3 m/s"
    assert v.max() < V_MAX and v.min() >= 0
    xy = torch.cat([tr.states[:, :2] for tr in res.tracks])
    extent = (xy.max(0).values - xy.min(0).values).tolist()
    assert extent[0] < 4 and extent[1] < 9  # about 3 m by 8 m
    rel = torch.cat([tr.heading_reliable for tr in res.tracks])
    assert 0.3 < float(rel.double().mean()) < 0.7
    for tr in res.tracks:
        back = reintegrate(tr)
        assert wrap_angle(back[:, 2] - tr.states[:, 2]).abs().max() < 1e-8
        assert (back[:, 3] - tr.states[:, 3]).abs().max() < 1e-8
    assert res.stats["position_residual_rms"] < 0.1


def test_causal_load_pairs_with_smoothed_and_ignores_the_future(tmp_path):
    t, xy, _ = walk_samples(noise=0.01)
    keep = (t < 4.5) | (t > 5.5)  # two segments
    t, xy = t[keep], xy[keep]
    f = write_csv(tmp_path / "w_translation.csv", t, xy)
    smooth = load_sfu_store_nav(f)
    causal = load_sfu_store_nav(f, causal=True)
    assert (
        [tr.name for tr in causal.tracks]
        == [tr.name for tr in smooth.tracks]
        == ["w_translation.csv:seg000", "w_translation.csv:seg001"]
    )
    for c, s in zip(causal.tracks, smooth.tracks):
        assert len(c) == len(s) and torch.equal(c.times, s.times) and c.recording == s.recording
        assert c.meta["estimate"] == "causal" and s.meta["estimate"] == "smoothed"
        assert not torch.equal(c.states, s.states)
        back = reintegrate(c)  # causal tracks keep the controls/dynamics invariant
        assert wrap_angle(back[:, 2] - c.states[:, 2]).abs().max() < 1e-9
        assert (back[:, 3] - c.states[:, 3]).abs().max() < 1e-9
    assert causal.stats["causal"] and not smooth.stats["causal"]
    # move every sample after t_cut (in both segments' future) by up to 0.5 m
    t_cut = 6.3
    rng = np.random.default_rng(1)
    xy2 = xy.copy()
    xy2[t > t_cut] += rng.uniform(-0.5, 0.5, size=(int((t > t_cut).sum()), 2))
    f2 = write_csv(tmp_path / "p_translation.csv", t, xy2)
    causal2 = load_sfu_store_nav(f2, causal=True)
    smooth2 = load_sfu_store_nav(f2)
    changed_smooth_past = False
    for c, c2, s, s2 in zip(causal.tracks, causal2.tracks, smooth.tracks, smooth2.tracks):
        assert torch.equal(c.times, c2.times)
        n = int(((c.times - T0) < t_cut - 1e-3).sum())  # grid states before the cut
        assert n >= 2
        torch.testing.assert_close(c.states[:n], c2.states[:n], atol=1e-12, rtol=0)
        torch.testing.assert_close(c.controls[: n - 1], c2.controls[: n - 1], atol=1e-12, rtol=0)
        torch.testing.assert_close(c.heading_std[:n], c2.heading_std[:n], atol=1e-12, rtol=0)
        assert torch.equal(c.heading_reliable[:n], c2.heading_reliable[:n])
        if n < len(c):
            assert (c.states[n:, :2] - c2.states[n:, :2]).abs().max() > 1e-2
            changed_smooth_past |= bool((s.states[:n, :2] - s2.states[:n, :2]).abs().max() > 1e-3)
    assert changed_smooth_past  # the smoother does see the perturbed future


def test_an_orientation_file_is_refused_where_positions_are_expected(tmp_path):
    """The orientation CSV has the same layout (time and three numbers) but its columns are angles:
    recognised by its name, or by its columns (all in [-pi, pi], the last one no marker height)."""
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.005, 0.012, 400))
    angles = np.stack([np.full_like(t, 3.0), 0.3 * np.sin(t), np.angle(np.exp(1j * 0.8 * t * 10))], -1)
    rows = "\n".join(",".join(repr(float(v)) for v in (T0 + ti, *a)) for ti, a in zip(t, angles)) + "\n"
    named = tmp_path / "vicon_hat_3_hat_3_orientation.csv"
    named.write_text(rows)
    with pytest.raises(DataError, match="orientation file"):
        load_sfu_store_nav(named)
    renamed = tmp_path / "positions.csv"
    renamed.write_text(rows)
    with pytest.raises(DataError, match="angles|orientation"):
        load_sfu_store_nav(renamed)
    # a real translation file with x, y inside [-pi, pi] and a marker height is fine
    tw, xy, _ = walk_samples(duration=3.0)
    assert load_sfu_store_nav(write_csv(tmp_path / "ok_translation.csv", tw, xy * 0.5)).tracks
