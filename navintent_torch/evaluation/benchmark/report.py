"""``benchmark.json``, ``benchmark.md`` (our rows beside the published ones) and the figures.

Published rows (:data:`PUBLISHED`), all on the same test files and the 8 + 12 protocol:

* **Constant velocity** ("Linear" in GeoTDM's table; ADE/FDE of the deterministic line): the row
  our ``cv`` point forecast must reproduce (like-for-like).
* **Social-GAN** (Gupta et al., CVPR 2018, Table 1, SGAN-20VP-20, best of 20). Its loader keeps
  only sequences with at least two fully present pedestrians and its minimum over the 20
  samples is taken per sequence (summed over its pedestrians), not per pedestrian: close to, but
  not exactly, our best-of-20.
* **Trajectron++** (Salzmann et al., ECCV 2020, Table 1): most likely (the mode of its latent and
  Gaussian mixture) and best of 20. These were made before a fix to its velocity preprocessing
  (``np.gradient``'s central difference put the next, future position into the last observed
  velocity; fixed in the repository on 2021-08-28, issues #26 and #40), so they are not
  like-for-like with any causal method. The best-of-20 figures after the fix are from a re-run
  of the ECCV code with the fixed derivative reported in Trajectron++ issue #53 (2021-11) and
  acknowledged by its author; that is the like-for-like best-of-20 row.

Not in the table: published KDE-NLL values (we found no source we could check) and coverage
(not reported by these papers).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

__all__ = ["PUBLISHED", "write_benchmark", "markdown_report", "plot_benchmark", "method_colours"]

_S = ("eth", "hotel", "univ", "zara1", "zara2")


def _rows(vals):
    return {s: {"ade": a, "fde": f} for s, (a, f) in zip(_S, vals)}


PUBLISHED = {
    "cv_linear": {
        "label": "Constant velocity (Linear)",
        "metric": "point",
        "source": "GeoTDM, table row 'Linear' (standard protocol, deterministic)",
        "like_for_like": "yes: our cv ADE/FDE",
        "scenes": _rows([(1.07, 2.28), (0.31, 0.61), (0.52, 1.16), (0.42, 0.95), (0.32, 0.72)]),
    },
    "sgan": {
        "label": "Social-GAN (SGAN-20VP-20)",
        "metric": "best_of_20",
        "source": "Gupta et al., Social GAN, CVPR 2018, Table 1",
        "like_for_like": "nearly: best of 20 per sequence, sequences with >= 2 pedestrians only",
        "scenes": _rows([(0.81, 1.52), (0.72, 1.61), (0.60, 1.26), (0.34, 0.69), (0.42, 0.84)]),
    },
    "tpp_ml": {
        "label": "Trajectron++ most likely",
        "metric": "point",
        "source": "Salzmann et al., Trajectron++, ECCV 2020, Table 1",
        "like_for_like": "no: made before the fix to its velocity preprocessing (its input saw the next position)",
        "scenes": _rows([(0.71, 1.66), (0.22, 0.46), (0.44, 1.17), (0.30, 0.79), (0.23, 0.59)]),
    },
    "tpp_best20": {
        "label": "Trajectron++ best of 20",
        "metric": "best_of_20",
        "source": "Salzmann et al., Trajectron++, ECCV 2020, Table 1",
        "like_for_like": "no: made before the fix to its velocity preprocessing",
        "scenes": _rows([(0.39, 0.83), (0.12, 0.21), (0.20, 0.44), (0.15, 0.33), (0.11, 0.25)]),
    },
    "tpp_best20_fixed": {
        "label": "Trajectron++ best of 20, velocity fix",
        "metric": "best_of_20",
        "source": "re-run with the fixed derivative, Trajectron++ GitHub issue #53 (2021), acknowledged by the author",
        "like_for_like": "yes: our best-of-20 (a third-party re-run, not a paper)",
        "scenes": _rows([(0.67, 1.18), (0.18, 0.28), (0.30, 0.54), (0.25, 0.41), (0.18, 0.32)]),
    },
}
"""Published ADE/FDE (m) per scene with their sources (see the module docstring)."""


def _f(v, nd=2):
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


def _pub_avg(p, scenes):
    vals = [p["scenes"].get(s) for s in scenes]
    if not vals or any(v is None for v in vals):
        return None
    return {k: sum(v[k] for v in vals) / len(vals) for k in ("ade", "fde")}


def markdown_report(res: dict, command: str | None = None) -> str:
    """The benchmark's tables in Markdown: our rows, then the published ones, with sources."""
    scenes = list(res["scenes"])
    b = res["settings"]["best_of"]
    lines = ["# ETH/UCY benchmark", ""]
    if command:
        lines += [f"`{command}`", ""]
    flags = []
    if res.get("quick"):
        flags.append("**--quick: a development run, not the benchmark**")
    sub = [s for s in scenes if res["scenes"][s]["subsampled"]]
    if sub:
        which = ", ".join(
            f"{s}: {res['scenes'][s]['n_windows']} of {res['scenes'][s]['n_windows_protocol']}" for s in sub
        )
        flags.append(f"**subsampled** ({which} windows): not the full benchmark")
    lines += [f + "  " for f in flags] + ([""] if flags else [])
    p = res["protocol"]
    lines += [
        f"Protocol: {p['n_obs']} observed + {p['n_pred']} predicted annotated frames ({p['annotation_step']} s), "
        f"every pedestrian in {p['window_len']} consecutive frames, stride {p['stride']}; leave one scene out; "
        f"errors against the raw annotations. Samples: {res['settings']['n_samples']} per window for KDE-NLL, the "
        f"first {b} for best-of-{b}. Point forecasts: "
        + "; ".join(f"{m}: {d}" for m, d in res["point_forecast"].items())
        + ".",
        "",
    ]
    lines += [
        "| scene | windows | "
        + " | ".join(
            [
                "method",
                "ADE",
                "FDE",
                f"ADE best-of-{b}",
                f"FDE best-of-{b}",
                "KDE-NLL",
                "NLL @4.8 s",
                "coverage 90 % @4.8 s",
            ]
        )
        + " |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    rows = [(s, res["scenes"][s]["n_windows"], res["scenes"][s]["methods"]) for s in scenes]
    rows.append(("average", sum(r[1] for r in rows), res["average"]))
    for s, n, ms in rows:
        for m in res["methods"]:
            r = ms[m]
            lines.append(
                f"| {s} | {n} | {m} | {_f(r['ade'])} | {_f(r['fde'])} | {_f(r[f'ade_best{b}'])} | "
                f"{_f(r[f'fde_best{b}'])} | {_f(r['kde_nll'])} | {_f(r.get('nll_final'))} | "
                f"{_f(r['coverage90'])} |"
            )
    lines += [
        "",
        "Published ADE/FDE (m) on the same test files:",
        "",
        "| row | " + " | ".join(scenes) + " | average | source | like-for-like with |",
        "|---|" + "---|" * (len(scenes) + 3),
    ]
    for _key, pub in PUBLISHED.items():
        cells = [
            f"{_f(pub['scenes'][s]['ade'])}/{_f(pub['scenes'][s]['fde'])}" if s in pub["scenes"] else "—"
            for s in scenes
        ]
        avg = _pub_avg(pub, scenes)
        lines.append(
            f"| {pub['label']} | " + " | ".join(cells) + f" | {_f(avg['ade']) + '/' + _f(avg['fde']) if avg else '—'}"
            f" | {pub['source']} | {pub['like_for_like']} |"
        )
    if "cv" in res["methods"]:
        lines += ["", "Check of the protocol: our cv ADE/FDE against the published constant-velocity row:", ""]
        for s in scenes:
            pub = PUBLISHED["cv_linear"]["scenes"].get(s)
            r = res["scenes"][s]["methods"]["cv"]
            if pub:
                da, df = r["ade"] / pub["ade"] - 1, r["fde"] / pub["fde"] - 1
                ok = "within 5 %" if abs(da) <= 0.05 and abs(df) <= 0.05 else "**off by more than 5 %**"
                lines.append(
                    f"- {s}: {r['ade']:.3f}/{r['fde']:.3f} vs {pub['ade']:.2f}/{pub['fde']:.2f} "
                    f"({da:+.1%} / {df:+.1%}): {ok}"
                )
    fitted = [(s, res["scenes"][s].get("model")) for s in scenes]
    fitted = [
        (s, m) for s, m in fitted if isinstance(m, dict) and ((m.get("info") or {}).get("fit") or {}).get("chosen")
    ]
    if fitted:
        lines += ["", "What `pf`'s model chose, per scene (fitted on the other scenes only):", ""]
        for s, m in fitted:
            ch = m["info"]["fit"]["chosen"]
            hb, md, sp = ch.get("habit") or {}, ch.get("model") or {}, ch.get("spread") or {}
            lines.append(
                f"- {s}: habit {hb.get('kind')} (speed bins {hb.get('speed_edges')}"
                f"{', persistence {:g}'.format(hb['persistence']) if hb.get('kind') == 'markov' and 'persistence' in hb else ''}), goals {md.get('target')} "
                f"at v_max {md.get('v_max')}, betas {md.get('betas')}, start {sp.get('start')}, noise x"
                f"{sp.get('noise')}, jitter {sp.get('jitter')}, tail {sp.get('tail')}"
                f"{', cell jitter' if sp.get('cell') else ''}"
                f"{', habit EM x' + str(ch['habit_em_iterations']) if ch.get('habit_em_iterations') else ''}, point "
                f"{(m.get('forecast') or {}).get('point', 'mean')}"
            )
    t = res["timing"]
    lines += [
        "",
        f"Time: {res['seconds']:.0f} s in all, scoring {t['scoring_wall_s']:.0f} s for {t['windows']} windows "
        f"({_f(t['windows_per_s'], 1)} windows/s), {res['executor'].get('executor')} with "
        f"{res['executor'].get('workers')} worker(s); worker seconds by phase: "
        + ", ".join(f"{k} {v:.0f}" for k, v in sorted(t["worker_seconds_by_phase"].items(), key=lambda kv: -kv[1]))
        + f". Machine: {res['machine'].get('cpu')}, {res['machine'].get('cores')} cores, load average "
        f"{res['machine'].get('load_average_at_start')} at the start.",
        "",
    ]
    for sk in res.get("skipped_scenes", []):
        lines.append(f"- skipped scene {sk['scene']}: {sk['reason']}")
    return "\n".join(lines) + "\n"


def method_colours(methods) -> dict:
    """``{method: colour}``: the methods in order on matplotlib's tab10 cycle (tab20 past ten), so
    that a method has one colour in every benchmark figure of a run."""
    from matplotlib import colormaps

    methods = list(methods)
    cmap = colormaps["tab10" if len(methods) <= 10 else "tab20"]
    return {m: cmap(i % cmap.N) for i, m in enumerate(methods)}


def plot_benchmark(res: dict, out_dir) -> list[str]:
    """Draw ``benchmark_ade_fde.png`` (ours beside the published rows) and
    ``benchmark_step_error.png`` (point-forecast error per step); returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    scenes = list(res["scenes"])
    b = res["settings"]["best_of"]
    colours = method_colours(res["methods"])  # one colour per method in both figures
    series = []
    for m in res["methods"]:
        series.append(
            (
                f"ours {m}",
                [res["scenes"][s]["methods"][m]["ade"] for s in scenes],
                [res["scenes"][s]["methods"][m]["fde"] for s in scenes],
                "-",
                colours[m],
            )
        )
        series.append(
            (
                f"ours {m} best-of-{b}",
                [res["scenes"][s]["methods"][m][f"ade_best{b}"] for s in scenes],
                [res["scenes"][s]["methods"][m][f"fde_best{b}"] for s in scenes],
                "//",
                colours[m],
            )
        )
    greys = ("0.35", "0.55", "0.72", "0.88")
    for key, grey in zip(("cv_linear", "sgan", "tpp_ml", "tpp_best20_fixed"), greys):
        p = PUBLISHED[key]
        series.append(
            (
                p["label"],
                [p["scenes"].get(s, {}).get("ade", float("nan")) for s in scenes],
                [p["scenes"].get(s, {}).get("fde", float("nan")) for s in scenes],
                "..",
                grey,
            )
        )
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    w = 0.8 / len(series)
    for ax, which, title in ((axes[0], 1, "ADE (m)"), (axes[1], 2, "FDE (m)")):
        for j, sr in enumerate(series):
            xs = [i + (j - (len(series) - 1) / 2) * w for i in range(len(scenes))]
            ax.bar(
                xs,
                sr[which],
                w,
                label=sr[0],
                hatch=sr[3] if sr[3] != "-" else None,
                color=sr[4],
                edgecolor="black",
                linewidth=0.3,
            )
        ax.set_xticks(range(len(scenes)))
        ax.set_xticklabels([f"{s}\n({res['scenes'][s]['n_windows']})" for s in scenes])
        ax.set_title(title)
        ax.grid(axis="y", alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, loc="lower center", ncol=4, frameon=False)
    fig.suptitle("ETH/UCY benchmark (8 observed, 12 predicted; windows per scene in brackets)")
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    f1 = "benchmark_ade_fde.png"
    fig.savefig(out_dir / f1, dpi=110)
    plt.close(fig)
    step = res["protocol"]["annotation_step"]
    fig, axes = plt.subplots(1, len(scenes), figsize=(3.2 * len(scenes), 3.2), squeeze=False)
    for ax, s in zip(axes[0], scenes):
        for m in res["methods"]:
            e = res["scenes"][s]["methods"][m]["step_error"]
            ax.plot([step * (k + 1) for k in range(len(e))], e, marker="o", ms=3, label=m, color=colours[m])
        ax.set_title(s)
        ax.set_xlabel("horizon (s)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("mean displacement error (m)")
    # below the panels, so that no curve of any scene is hidden (ablations plot ten methods)
    handles, labels = axes[0][0].get_legend_handles_labels()
    ncol = min(len(labels), 5)
    rows = -(-len(labels) // ncol)
    fig.legend(handles, labels, fontsize=8, loc="lower center", ncol=ncol, frameon=False)
    fig.tight_layout(rect=(0, 0.06 + 0.05 * rows, 1, 1))
    f2 = "benchmark_step_error.png"
    fig.savefig(out_dir / f2, dpi=110)
    plt.close(fig)
    return [f1, f2]


def _plain(x):
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    if hasattr(x, "item") and callable(x.item):
        return x.item()
    return x


def write_benchmark(res: dict, out_dir, figures: bool = True, command: str | None = None) -> dict:
    """Write ``benchmark.json``, ``benchmark.md`` and (with ``figures``) the figures into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    res["published"] = PUBLISHED
    if figures:
        res["figures"] = plot_benchmark(res, out_dir)
    res = _plain(res)
    (out_dir / "benchmark.json").write_text(json.dumps(res, indent=1))
    (out_dir / "benchmark.md").write_text(markdown_report(res, command or res.get("command")))
    return res
