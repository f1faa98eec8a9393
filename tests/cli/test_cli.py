import json
import subprocess
import sys

import torch

from navintent_torch.cli import main
from navintent_torch.model.ttr import SMALL_SETTINGS, load_or_build


def test_ttr_query_prints_table_values(capsys):
    states = [[-3.0, 0.0, 0.0, 1.0], [0.0, 0.0, 3.0, 0.0], [20.0, 5.0, 1.0, 0.0]]
    assert main(["ttr", "query", "--preset", "small", "--quiet", "--states", json.dumps(states)]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    expect = load_or_build(SMALL_SETTINGS, progress=False).double()(torch.tensor(states, dtype=torch.float64))
    assert len(out) == 3
    assert max(abs(a - b) for a, b in zip(out, expect.tolist())) < 1e-5


def test_ttr_query_rejects_bad_json(capsys):
    try:
        main(["ttr", "query", "--preset", "small", "--states", "[[1, 2"])
    except SystemExit as exc:
        assert "JSON" in str(exc)
    else:
        raise AssertionError("bad JSON accepted")


def test_ttr_query_rejects_bad_shape(capsys):
    assert main(["ttr", "query", "--preset", "small", "--quiet", "--states", "[[1, 2, 3]]"]) == 2
    assert "shape" in capsys.readouterr().err


def test_corrupt_cache_gives_clear_error(tmp_path, capsys):
    from navintent_torch.model.ttr import cache_path

    cache_path(SMALL_SETTINGS, tmp_path).write_bytes(b"junk")
    code = main(
        ["ttr", "query", "--preset", "small", "--quiet", "--cache-dir", str(tmp_path), "--states", "[[1, 0, 0, 0]]"]
    )
    assert code == 2
    assert "cannot read TTR table" in capsys.readouterr().err


def test_console_script_is_installed():
    proc = subprocess.run([sys.executable, "-m", "navintent_torch.cli", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "ttr" in proc.stdout
