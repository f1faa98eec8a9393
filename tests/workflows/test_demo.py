"""``demo_command`` (behind ``make demo``) end to end at a tiny size: the synthetic evaluation of every
method, the tables it prints and the files it writes, and the real-data branch where the data is found."""

import json
import math

from navintent_torch.utils.paths import default_data_dir
from navintent_torch.workflows import demo as demo_module
from navintent_torch.workflows.demo import demo_command


def _check_results(folder, methods):
    res = json.loads((folder / "results.json").read_text())
    assert set(methods) <= set(res["methods"]) and res["n_predictions"] > 0
    for m in methods:
        for key in ("ade", "fde", "nll", "coverage90"):
            assert all(math.isfinite(v) for v in res["methods"][m][key].values() if v is not None), (m, key)
        assert res["methods"][m]["ade"]["0.2"] is not None
    assert (folder / "results.md").exists() and (folder / "ade_vs_horizon.png").stat().st_size > 0
    return res


def test_demo_command_end_to_end(tmp_path, monkeypatch, capsys):
    """The demo's own calls, with the evaluations shrunk (3 simulated people, horizons of 1-2 steps,
    20 particles; on real data one track and two methods), on the small table; with SFU-Store-Nav
    where ``../shared/data`` has it (fit on the first 70 %, goals from the training part), else the
    message that the real data was not found."""
    calls = []
    real = demo_module.evaluate_command

    def shrunk(dataset, **kwargs):
        calls.append((dataset, dict(kwargs)))
        kwargs.update(n=3, horizons="0.2,0.4", particles=20, stride=max(int(kwargs.get("stride", 5)), 12))
        if dataset != "synthetic":
            kwargs.update(max_tracks=1, methods="pf,cv", horizons="0.2")
        return real(dataset, **kwargs)

    monkeypatch.setattr(demo_module, "evaluate_command", shrunk)
    root = default_data_dir()
    has_sfu = (root / "sfu_store_nav").exists()
    out = tmp_path / "demo"
    if not has_sfu:
        (tmp_path / "no-data").mkdir()  # a folder without sfu_store_nav/ (one that does not exist is an error)
    data = str(root) if has_sfu else str(tmp_path / "no-data")
    summary = demo_command(out=str(out), preset="small", data=data, quick=True, progress=False)
    printed = capsys.readouterr().out
    # synthetic people: every method, tables printed, files written
    assert summary["synthetic"] == str(out / "synthetic")
    assert calls[0][0] == "synthetic" and calls[0][1]["preset"] == "small" and calls[0][1]["n"] == 6  # --quick
    res = _check_results(out / "synthetic", ("pf", "bf", "waca", "cv"))
    assert res["table"]["preset"] == "small"
    for m in ("pf", "bf", "waca", "cv"):
        assert f"| {m} |" in printed
    assert "ADE" in printed and "wrote" in printed
    if has_sfu:
        assert summary == {"synthetic": str(out / "synthetic"), "sfu-store-nav": str(out / "sfu")}
        dataset, kwargs = calls[1]
        assert dataset == "sfu-store-nav" and kwargs["split"] == 0.7 and kwargs["goal_seed"] == "train"
        assert kwargs["methods"] == "pf,pf-thesis,waca,cv" and kwargs["model"] == "fit"  # small preset: fitted now
        res = _check_results(out / "sfu", ("pf", "cv"))
        assert res["dataset"] == "sfu-store-nav" and "SFU-Store-Nav from" in printed
    else:
        assert summary == {"synthetic": str(out / "synthetic")} and len(calls) == 1
        assert "no real data at" in printed
