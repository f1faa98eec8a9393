"""navintent replay: frames read from ETH/UCY and SFU-Store-Nav files, the animation and replay.json
written (and not overwritten), and the command line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from navintent_torch import HumanModel
from navintent_torch.cli import build_parser, main
from navintent_torch.online.replay import read_frames, replay


def _eth_file(tmp_path, n_frames=20):
    rows = []
    for f in range(n_frames):
        for pid, (x0, y0, vx, vy, first) in {
            1: (0.0, 0.0, 1.0, 0.2, 0),
            4: (5.0, 2.0, -0.8, 0.3, 3),
            9: (2.0, -3.0, 0.1, 1.1, 8),
        }.items():
            if f >= first and not (pid == 4 and f == 12):  # pedestrian 4 is missed once
                t = 0.4 * (f - first)
                rows.append((100 + 10 * f, pid, x0 + vx * t, y0 + vy * t))
    rng = np.random.default_rng(0)
    rng.shuffle(rows)  # the file's row order does not matter
    path = tmp_path / "scene.txt"
    path.write_text("".join(f"{fr:.1f}\t{pid:.1f}\t{x:.4f}\t{y:.4f}\n" for fr, pid, x, y in rows))
    return path


def test_eth_frames_in_time_order_and_cut(tmp_path):
    path = _eth_file(tmp_path)
    frames = read_frames("eth-ucy", path)
    assert len(frames) == 20
    assert all(b[0] > a[0] for a, b in zip(frames, frames[1:]))
    t0 = frames[0][0]
    assert t0 == pytest.approx(100 * 0.04)
    assert frames[0][1].tolist() == [1] and frames[10][1].tolist() == [1, 4, 9] and frames[12][1].tolist() == [1, 9]
    np.testing.assert_allclose(frames[10][2][0], [4.0, 0.8], atol=1e-4)
    cut = read_frames("eth-ucy", path, start=2.0, duration=1.2)
    assert [round(f[0] - t0, 6) for f in cut] == [2.0, 2.4, 2.8, 3.2]
    with pytest.raises(ValueError, match="no detection"):
        read_frames("eth-ucy", path, start=100.0)
    with pytest.raises(ValueError, match="directory"):
        read_frames("eth-ucy", tmp_path)
    with pytest.raises(ValueError, match="unknown data set"):
        read_frames("zara", path)


def test_sfu_frames_are_one_person(tmp_path):
    t = 1.6e9 + np.cumsum(np.r_[0.0, np.full(50, 0.0086)])
    path = tmp_path / "x_translation.csv"
    path.write_text("".join(f"{a:.4f},{0.5 * (a - t[0]):.4f},0.1,1.7\n" for a in t))
    frames = read_frames("sfu-store-nav", path)
    assert len(frames) == 51 and all(f[1].tolist() == [0] for f in frames)


@pytest.fixture(scope="module")
def small_model_h04(small_table):
    return HumanModel.thesis(small_table, h=0.4)


def test_replay_writes_animation_and_json(tmp_path, small_model_h04):
    path = _eth_file(tmp_path, n_frames=13)
    out = tmp_path / "out"
    res = replay(
        "eth-ucy",
        path,
        out,
        duration=None,
        model=small_model_h04,
        particles=20,
        snapshots=2,
        dpi=30,
        mp4=False,
        progress=False,
    )
    assert (out / "replay.gif").exists() and (out / "replay.json").exists()
    with Image.open(out / "replay.gif") as im:
        assert im.n_frames == res["video_frames"] == 13
    saved = json.loads((out / "replay.json").read_text())
    assert saved["latency_ms"]["median"] > 0 and len(saved["frames"]) == 13
    assert [f["people"] for f in saved["frames"]][10] == 3
    assert all(math.isfinite(f["latency_ms"]) for f in saved["frames"])
    assert saved["person"] == 1  # seen most often
    assert saved["stats"]["people_created"] == 3 and saved["stats"]["ids_reused"] == 0  # missed once: predicted through
    pngs = [o for o in saved["outputs"] if o.endswith(".png")]
    assert len(pngs) == 2 and all((out / o).exists() for o in pngs)
    with pytest.raises(ValueError, match="already holds a replay"):
        replay("eth-ucy", path, out, model=small_model_h04, progress=False)
    before = (out / "replay.json").read_text()
    assert json.loads(before)["outputs"] == saved["outputs"]


def test_replay_command_line(tmp_path, small_table):
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    assert "replay" in sub.choices
    path = _eth_file(tmp_path, n_frames=8)
    out = tmp_path / "cli"
    code = main(
        [
            "replay",
            "--dataset",
            "eth-ucy",
            "--data",
            str(path),
            "--out",
            str(out),
            "--preset",
            "small",
            "--particles",
            "20",
            "--snapshots",
            "0",
            "--dpi",
            "30",
            "--no-mp4",
            "--quiet",
            "--person",
            "4",
        ]
    )
    assert code == 0
    res = json.loads((out / "replay.json").read_text())
    assert res["person"] == 4 and res["horizons"] == [1.2, 2.4, 3.6] and res["video_frames"] == 8
    assert (
        main(["replay", "--dataset", "eth-ucy", "--data", str(path), "--out", str(out), "--preset", "small", "--quiet"])
        == 2
    )  # refuses to overwrite
    assert (
        main(
            [
                "replay",
                "--dataset",
                "eth-ucy",
                "--data",
                str(path),
                "--out",
                str(tmp_path / "h"),
                "--preset",
                "small",
                "--horizons",
                "1.0",
                "--quiet",
            ]
        )
        == 2
    )  # not a multiple of 0.4 s
    assert torch.get_num_threads() >= 1
