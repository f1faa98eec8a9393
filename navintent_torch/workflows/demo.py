"""The body of ``navintent demo``: every method on simulated people, plus SFU-Store-Nav where the data is found."""

from __future__ import annotations

from pathlib import Path

from ..utils.outputs import check_output_dir
from .evaluate import REPORT_FILES, default_data_dir, evaluate_command

__all__ = ["demo_command", "SFU_MODEL"]

SFU_MODEL = Path(__file__).resolve().parents[2] / "checkpoints" / "model-sfu.pt"
"""The human model fitted on the first 70 % of SFU-Store-Nav (``navintent fit-model``, see README)."""


def demo_command(
    out: str = "results/demo",
    preset: str = "default",
    data: str | None = None,
    quick: bool = False,
    progress: bool = True,
    force: bool = False,
) -> dict:
    """The main job on built-in synthetic data, plus real data where it is found (``data``: the
    folder holding ``sfu_store_nav/``; one given that does not exist is an error). The output
    folders are checked before any work; ``force`` allows overwriting files tracked by git there.

    Raises:
        ValueError: an output folder that cannot be written (or holds tracked results without ``force``).
        FileNotFoundError: a ``data`` folder that does not exist.
    """
    if data is not None and not Path(data).is_dir():
        raise FileNotFoundError(f"--data {data} is not a folder (it should hold sfu_store_nav/)")
    for sub in ("synthetic", "sfu"):
        check_output_dir(Path(out) / sub, force=force, what="demo output folder", writes=REPORT_FILES)
    summary = {}
    n = 6 if quick else 24
    print(f"[demo] synthetic evaluation of pf, bf, waca, cv on {n} simulated people ...", flush=True)
    res = evaluate_command(
        "synthetic", out=str(Path(out) / "synthetic"), preset=preset, n=n, stride=10, progress=progress, force=force
    )
    _print_tables(res, Path(out) / "synthetic")
    summary["synthetic"] = str(Path(out) / "synthetic")
    root = Path(data) if data else default_data_dir()
    sfu = root / "sfu_store_nav"
    if sfu.exists():
        # the fitted human model: the committed fit of the first 70 % where it matches the table
        # preset (fitted by the command in README), else fitted here (the smaller search)
        model = str(SFU_MODEL) if (preset == "default" and SFU_MODEL.is_file()) else "fit"
        print(
            f"[demo] SFU-Store-Nav from {sfu}: fit on the first 70 %, score the last 30 % (the fitted model "
            f"{'from ' + model if model != 'fit' else 'fitted now'}, the thesis model beside it) ...",
            flush=True,
        )
        res = evaluate_command(
            "sfu-store-nav",
            data=str(sfu),
            out=str(Path(out) / "sfu"),
            split=0.7,
            methods="pf,pf-thesis,waca,cv",
            preset=preset,
            stride=10 if quick else 5,
            goal_seed="train",
            progress=progress,
            force=force,
            model=model,
            quick_fit=True,
        )
        _print_tables(res, Path(out) / "sfu")
        summary["sfu-store-nav"] = str(Path(out) / "sfu")
    else:
        print(f"[demo] no real data at {root} (pass --data): skipping the real-data evaluation")
    return summary


def _print_tables(res, where: Path):
    from ..evaluation.report import markdown_tables

    print(markdown_tables(res))
    print(
        f"[demo] wrote {where}/results.json, results.md and figures ({', '.join(Path(p).name for p in res.get('figures', {}).values())})"
    )
