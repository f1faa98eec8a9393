"""The body of ``navintent demo``: every method on simulated people, plus SFU-Store-Nav where the data is found."""

from __future__ import annotations

from pathlib import Path

from .evaluate import default_data_dir, evaluate_command

__all__ = ['demo_command']


def demo_command(out: str = "results/demo", preset: str = "default", data: str | None = None, quick: bool = False,
                 progress: bool = True) -> dict:
    """The main job on built-in synthetic data, plus real data where it is found."""
    summary = {}
    n = 6 if quick else 24
    print(f"[demo] synthetic evaluation of pf, bf, waca, cv on {n} simulated people ...", flush=True)
    res = evaluate_command("synthetic", out=str(Path(out) / "synthetic"), preset=preset, n=n, stride=10,
                           progress=progress)
    _print_tables(res, Path(out) / "synthetic")
    summary["synthetic"] = str(Path(out) / "synthetic")
    root = Path(data) if data else default_data_dir()
    sfu = root / "sfu_store_nav"
    if sfu.exists():
        print(f"[demo] SFU-Store-Nav from {sfu}: fit on the first 70 %, score the last 30 % ...", flush=True)
        res = evaluate_command("sfu-store-nav", data=str(sfu), out=str(Path(out) / "sfu"), split=0.7,
                               preset=preset, stride=10 if quick else 5, goal_seed="train", progress=progress)
        _print_tables(res, Path(out) / "sfu")
        summary["sfu-store-nav"] = str(Path(out) / "sfu")
    else:
        print(f"[demo] no real data at {root} (pass --data): skipping the real-data evaluation")
    return summary


def _print_tables(res, where: Path):
    from ..evaluation.report import markdown_tables
    print(markdown_tables(res))
    print(f"[demo] wrote {where}/results.json, results.md and figures ({', '.join(Path(p).name for p in res.get('figures', {}).values())})")
