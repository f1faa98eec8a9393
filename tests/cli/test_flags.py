"""Bad flags and bad output paths on the command line: each is one clear error (exit status 2,
``navintent: error: ...`` naming the option) before any work, never a silent default, a
traceback after the work, or a file written over."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from navintent_torch.cli import main

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def eth_file(tmp_path_factory):
    """Three pedestrians walking straight lines for 30 annotated frames (0.4 s apart)."""
    rows = []
    for p in range(3):
        for k in range(30):
            rows.append((10 * k, p, 0.5 * k + p, 0.1 * k - p))
    f = tmp_path_factory.mktemp("eth") / "tiny.txt"
    np.savetxt(f, np.array(rows), fmt="%.4f", delimiter="\t")
    return f


def _fails(capsys, argv, *words):
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, (code, err)
    assert err.startswith("navintent: error:") and len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    return err


@pytest.mark.parametrize("split", ["1.5", "-0.3", "1.0", "0", "nan"])
def test_split_outside_zero_one_is_an_error(capsys, tmp_path, eth_file, split):
    _fails(
        capsys,
        [
            "evaluate",
            "--dataset",
            "eth-ucy",
            "--data",
            str(eth_file),
            "--split",
            split,
            "--methods",
            "cv",
            "--preset",
            "small",
            "--out",
            str(tmp_path / "o"),
            "--quiet",
        ],
        "--split",
    )
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "argv,words",
    [
        (["--max-tracks", "-1"], ["--max-tracks"]),
        (["--max-tracks", "0"], ["--max-tracks"]),
        (["--methods", "cv,cv"], ["--methods", "twice"]),
        (["--methods", "pf,pf"], ["--methods", "twice"]),
        (["--methods", ""], ["--methods"]),
        (["--methods", "cv,oracle"], ["oracle"]),
        (["--horizons", "inf"], ["--horizons"]),
        (["--horizons", "nan"], ["--horizons"]),
        (["--horizons", "0.4,0.4"], ["twice"]),
        (["--horizons", "0.5"], ["0.5 s", "0.4 s and 0.8 s"]),  # h = 0.4 s
        (["--train", "nowhere.txt", "--split", "0.5"], ["not both"]),
        (["--seed", "-1"], ["--seed"]),
    ],
)
def test_bad_evaluate_flags_are_errors_and_write_nothing(capsys, tmp_path, eth_file, argv, words):
    out = tmp_path / "o"
    _fails(
        capsys,
        [
            "evaluate",
            "--dataset",
            "eth-ucy",
            "--data",
            str(eth_file),
            "--methods",
            "cv",
            "--preset",
            "small",
            "--out",
            str(out),
            "--quiet",
        ]
        + argv,
        *words,
    )
    assert not (out / "results.json").exists()


def test_default_horizons_follow_the_data_and_are_labelled_as_scored(capsys, tmp_path, eth_file):
    out = tmp_path / "o"
    assert (
        main(
            [
                "evaluate",
                "--dataset",
                "eth-ucy",
                "--data",
                str(eth_file),
                "--methods",
                "cv",
                "--preset",
                "small",
                "--out",
                str(out),
                "--quiet",
                "--warmup",
                "2",
                "--stride",
                "3",
            ]
        )
        == 0
    )
    res = json.loads((out / "results.json").read_text())
    assert res["h"] == 0.4
    assert res["horizon_steps"] == {"0.4": 1, "0.8": 2, "1.2": 3, "2.4": 6, "4.8": 12}
    assert res["horizons"] == list(res["methods"]["cv"]["ade"])
    # the loaders' counts are in results.json (and results.md)
    assert res["hygiene"]["observed"]["ghosts_gated"] == 0 == res["hygiene"]["truth"]["ghosts_gated"]
    assert "ghost samples gated" in (out / "results.md").read_text()


@pytest.mark.parametrize("make", ["file", "under-file"])
def test_evaluate_output_path_is_checked_before_the_work(capsys, tmp_path, eth_file, make):
    blocker = tmp_path / "taken"
    blocker.write_text("not a folder")
    out = blocker if make == "file" else blocker / "sub"
    _fails(
        capsys,
        [
            "evaluate",
            "--dataset",
            "eth-ucy",
            "--data",
            str(eth_file),
            "--methods",
            "cv",
            "--preset",
            "small",
            "--out",
            str(out),
            "--quiet",
        ],
        str(blocker),
    )
    assert blocker.read_text() == "not a folder"


def test_synth_checks_its_arguments_and_output_before_the_work(capsys, tmp_path):
    folder = tmp_path / "d"
    folder.mkdir()
    _fails(capsys, ["synth", "--out", str(folder), "--n", "2", "--preset", "small", "--quiet"], "is a folder")
    assert list(tmp_path.iterdir()) == [folder] and not list(folder.iterdir())  # no stray d.tmp
    _fails(
        capsys,
        ["synth", "--out", str(tmp_path / "s.pt"), "--seed", "99999999999999999999", "--preset", "small", "--quiet"],
        "--seed",
    )
    _fails(capsys, ["synth", "--out", str(tmp_path / "s.pt"), "--n", "0", "--preset", "small", "--quiet"], "--n")
    (tmp_path / "f").write_text("x")
    _fails(capsys, ["synth", "--out", str(tmp_path / "f" / "s.pt"), "--preset", "small", "--quiet"], "lies under")


def test_bench_and_posterior_check_check_outputs_first(capsys, tmp_path):
    folder = tmp_path / "d.json"
    folder.mkdir()
    _fails(capsys, ["perf", "--out", str(folder), "--quick", "--quiet"], "is a folder")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    _fails(capsys, ["posterior-check", "--out", str(blocker), "--preset", "small", "--quiet", "--no-data"], "is a file")
    _fails(capsys, ["posterior-check", "--out", str(tmp_path / "pc"), "--sbc-bins", "0", "--quiet"], "--sbc-bins")
    _fails(capsys, ["posterior-check", "--out", str(tmp_path / "pc"), "--max-windows", "0", "--quiet"], "--max-windows")
    _fails(
        capsys,
        [
            "posterior-check",
            "--out",
            str(tmp_path / "pc"),
            "--data",
            str(tmp_path / "typo"),
            "--quiet",
            "--preset",
            "small",
        ],
        "typo",
        "does not exist",
    )
    assert not (tmp_path / "pc").exists()


def test_ttr_cache_dir_that_is_a_file_is_refused_before_solving(capsys, tmp_path):
    blocker = tmp_path / "cache"
    blocker.write_text("x")
    _fails(capsys, ["ttr", "build", "--preset", "small", "--cache-dir", str(blocker), "--quiet"], "is a file")
    _fails(capsys, ["ttr", "build", "--preset", "small", "--cache-dir", str(blocker / "sub"), "--quiet"], "lies under")


def test_fit_residual_flags_and_outputs(capsys, tmp_path):
    data = REPO / ".." / "shared" / "data" / "sfu_store_nav"
    base = ["fit-residual", "--data", str(data), "--quiet", "--preset", "small"]
    _fails(capsys, base + ["--out", str(tmp_path / "r.pt"), "--max-windows", "-1"], "--max-windows")
    _fails(capsys, base + ["--out", str(tmp_path / "r.pt"), "--max-windows", "0"], "--max-windows")
    _fails(capsys, base + ["--out", str(tmp_path / "r.pt"), "--episode", "1"], "--episode")
    _fails(capsys, base + ["--out", str(tmp_path / "r.pt"), "--split", "1.5"], "--split")
    folder = tmp_path / "dir"
    folder.mkdir()
    _fails(capsys, base + ["--out", str(folder)], "is a folder")
    assert not list(tmp_path.glob("*.tmp")) and not list(folder.iterdir())
    from navintent_torch.cli import build_parser

    assert build_parser().parse_args(["fit-residual"]).out is None  # the default is not a committed file


def test_no_command_overwrites_a_tracked_file_by_default(capsys, tmp_path):
    """The committed residual checkpoint is tracked by git: fit-residual refuses to write over it
    without --force (before loading anything), and its default output lies under results/."""
    ckpt = REPO / "checkpoints" / "residual-sfu.pt"
    tracked = subprocess.run(["git", "ls-files", "--error-unmatch", str(ckpt)], cwd=REPO, capture_output=True)
    if tracked.returncode != 0:
        pytest.skip("not a git checkout with the committed checkpoints")
    before = ckpt.read_bytes()
    _fails(capsys, ["fit-residual", "--out", str(ckpt), "--quiet", "--preset", "small"], "tracked by git", "--force")
    assert ckpt.read_bytes() == before
    from navintent_torch.utils.outputs import OutputPathError, check_output_dir

    with pytest.raises(OutputPathError, match="tracked"):
        check_output_dir(REPO / "checkpoints", writes=("residual-sfu-loss.png",))


def test_demo_checks_its_output_folders_and_data_before_the_work(capsys, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    _fails(capsys, ["demo", "--out", str(blocker), "--quick", "--quiet", "--preset", "small"], "lies under")
    _fails(
        capsys,
        [
            "demo",
            "--out",
            str(tmp_path / "d"),
            "--data",
            str(tmp_path / "typo"),
            "--quick",
            "--quiet",
            "--preset",
            "small",
        ],
        "typo",
    )
    assert not (tmp_path / "d").exists()


def test_fit_model_checks_its_output_first(capsys, tmp_path):
    (tmp_path / "f").write_text("x")
    _fails(
        capsys,
        [
            "fit-model",
            "--dataset",
            "sfu-store-nav",
            "--out",
            str(tmp_path / "f" / "m.pt"),
            "--quiet",
            "--preset",
            "small",
        ],
        "lies under",
    )
    _fails(
        capsys,
        [
            "fit-model",
            "--dataset",
            "sfu-store-nav",
            "--out",
            str(tmp_path / "m.pt"),
            "--split",
            "1.5",
            "--quiet",
            "--preset",
            "small",
        ],
        "--split",
    )
    for bad, says in (
        ("{nope", "not JSON"),
        ("[1]", "object of FitModelConfig fields"),
        ('{"habit_speed_quantile": [[0.5]]}', "unknown"),
        ('{"habit_speed_quantiles": [[0.5, 0.25]]}', "habit_speed_quantiles"),
    ):
        _fails(
            capsys,
            [
                "fit-model",
                "--dataset",
                "sfu-store-nav",
                "--out",
                str(tmp_path / "m.pt"),
                "--quiet",
                "--preset",
                "small",
                "--fit-overrides",
                bad,
            ],
            says,
        )
    assert not (tmp_path / "m.pt").exists()


def test_fit_config_lays_overrides_over_the_search():
    from navintent_torch.workflows.fit_model import QUICK_FIT, fit_config

    base = fit_config("eth-ucy", quick=True)
    assert (base.episode, base.observed, base.max_pieces) == (20, 8, QUICK_FIT["max_pieces"])
    cfg = fit_config(
        "eth-ucy", quick=True, overrides={"habit_speed_quantiles": [[0.25, 0.5, 0.75]], "noise_scales": [0.5]}
    )
    assert cfg.habit_speed_quantiles == ((0.25, 0.5, 0.75),) and cfg.noise_scales == (0.5,)
    assert cfg.episode == 20 and cfg.tail_fractions == base.tail_fractions
    assert fit_config("sfu-store-nav").episode is None
