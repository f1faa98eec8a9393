"""Writing evaluation results: ``results.json``, Markdown tables and the error-versus-horizon figures."""

from __future__ import annotations

import json
from pathlib import Path

from .harness import _hkey

__all__ = ["write_report"]


def write_report(results: dict, out_dir: str | Path) -> dict:
    """Write ``results.json``, ``results.md`` and the error/NLL-versus-horizon figures to ``out_dir``."""
    from ..utils.outputs import write_text_atomic
    from ..utils.plotting import make_figure, plot_error_vs_horizon, save_figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "results.json", json.dumps(results, indent=2))
    write_text_atomic(out / "results.md", markdown_tables(results))
    hs = [float(h) for h in results["horizons"]]
    figs = {}
    for key, label in (("ade", "ADE (m)"), ("fde", "FDE (m)"), ("nll", "NLL (nats)"), ("coverage90", "90% coverage")):
        fig, ax = make_figure(1, 1, figsize=(6, 4))
        series = {
            m: [float("nan") if r[key][_hkey(h)] is None else r[key][_hkey(h)] for h in hs]
            for m, r in results["methods"].items()
        }
        plot_error_vs_horizon(ax, hs, series, title=f"{results['dataset']}: {label}", ylabel=label)
        figs[key] = str(save_figure(fig, out / f"{key}_vs_horizon.png"))
    results["figures"] = figs
    write_text_atomic(out / "results.json", json.dumps(results, indent=2))
    return results


def markdown_tables(results: dict) -> str:
    """The results as Markdown tables (one per metric, methods x horizons)."""
    hs = results["horizons"]
    lines = [
        f"### {results['dataset']} (h = {results['h']} s, {results['n_tracks']} tracks, "
        f"up to {results['n_predictions']} scored predictions per horizon)",
        "",
    ]

    def fmt(v, nd=3):
        return "—" if v is None else f"{v:.{nd}f}"

    for key, label in (("ade", "ADE (m)"), ("fde", "FDE (m)"), ("nll", "NLL (nats)"), ("coverage90", "coverage90")):
        lines.append(f"| {label} | " + " | ".join(f"{h} s" for h in hs) + " |")
        lines.append("|---|" + "---|" * len(hs))
        for m, r in results["methods"].items():
            lines.append(f"| {m} | " + " | ".join(fmt(r[key][h]) for h in hs) + " |")
        lines.append("")
    lines.append("| DE (mean abs. error of the predicted mean) | x (m) | y (m) | theta (rad) | v (m/s) |")
    lines.append("|---|---|---|---|---|")
    for m, r in results["methods"].items():
        for k in ("1", "3"):
            de = r["de"].get(k)
            if de:
                lines.append(f"| {m}, k = {k} | " + " | ".join(fmt(de[n]) for n in ("x", "y", "theta", "v")) + " |")
    lines.append("")
    lines.append("| seconds per trajectory-step | " + " | ".join(results["methods"]) + " |")
    lines.append("|---|" + "---|" * len(results["methods"]))
    lines.append(
        "| | " + " | ".join(f"{r['seconds_per_step'] * 1e3:.1f} ms" for r in results["methods"].values()) + " |"
    )
    hyg = results.get("hygiene")
    if hyg:
        lines.append("")
        lines.append("Data hygiene (counts of the loaded files, before any split):")
        for role, st in hyg.items():
            if not isinstance(st, dict):
                continue
            clips = st.get("clip_counts", {})
            lines.append(
                f"- {role}: {st.get('samples', 0)} samples, {st.get('ghosts_gated', 0)} ghost samples gated "
                f"({st.get('gate_resets', 0)} gate re-starts), {st.get('dropped_short', 0)} short segments "
                f"dropped, {st.get('gaps_split', 0)} gaps split, clipped: "
                + ", ".join(f"{k} {v}" for k, v in clips.items())
            )
    return "\n".join(lines) + "\n"
