"""The value residual on top of the fitted human model, on the standard ETH/UCY benchmark (leave one scene out).

    OMP_NUM_THREADS=1 python experiments/residual_on_fit.py --data ../shared/data/eth_ucy \\
        --out results/residual_on_fit [--scenes eth hotel univ zara1] [--max-windows 600] \\
        [--pieces 300] [--epochs 25] [--samples 2000]

For each test scene (eth, hotel, univ, zara1), on the *other* scenes' files only:

1. the base model: ``scene_model("fit", plan, fit_overrides=QUICK_FIT)``, exactly what
   ``navintent benchmark --model fit --quick-fit`` fits for that scene (``train/`` files to fit,
   ``val/`` files to validate);
2. the residual on top of it (:func:`navintent_torch.learn.fit.fit_residual_on_model`): the base's
   table, habit prior and filter settings; fitted on pieces of 20 states (8 observed + 12
   predicted, the protocol's window) of the causal estimates of the same ``train/`` files, the goal
   hypotheses the base filter's belief per step; early stopping on the online filter's predictive
   NLL of pieces of the ``val/`` files (``--pieces`` training pieces, half as many validation
   pieces, seeded);
3. the benchmark's scoring of the scene (the windows of ``navintent benchmark --max-windows N``:
   at most N evenly spread windows, the benchmark's seeds and random streams) for ``pf`` (the
   fitted model), ``pf+residual`` (the fitted model with the residual: same filter and forecast
   settings) and ``cv``, with the benchmark's own chunk function, merge and averages.

Nothing of the scored scene is used for any fit. Writes ``residual_on_fit.json`` (per scene and
average: ADE, FDE, NLL @4.8 s, KDE-NLL, coverage90, best-of-20, the fits' losses and seconds) and
``residual_on_fit.md`` (the table) in ``--out``; refuses to overwrite them without ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

KEYS = ("ade", "fde", "nll_final", "kde_nll", "coverage90")


def _tracks(files):
    from navintent_torch.data import load_dataset

    out = []
    for f in files:
        out.extend(load_dataset("eth-ucy", str(f), causal=True).tracks)
    return out


def _score(plan, methods: dict, cv, settings, protocol, max_windows, progress: bool) -> dict:
    """The benchmark's scores of ``plan``'s windows for every ``{label: model or None (cv)}``."""
    import torch

    from navintent_torch.evaluation.benchmark.protocol import make_windows
    from navintent_torch.evaluation.benchmark.runner import SceneContext, merge_chunks, score_chunk
    from navintent_torch.workflows.benchmark import _subsample, aggregate

    win = make_windows(plan.test_files, plan.scene, protocol, settings.seed)
    n_all = len(win)
    idx = _subsample(n_all, max_windows)
    if idx is not None:
        win = win.index(idx)
    out = {"n_windows": len(win), "n_windows_protocol": n_all, "methods": {}}
    for label, model in methods.items():
        m = "cv" if model is None else "pf"
        ctx = SceneContext(
            plan.scene, protocol, settings, (m,), cv if m == "cv" else None, None if m == "cv" else model
        )
        chunks, t0 = [], time.perf_counter()
        rng = range(0, len(win), settings.chunk_size)
        if progress:
            from navintent_torch.utils.progress import progress_bar

            rng = progress_bar(rng, desc=f"{plan.scene} {label}", unit="chunk")
        for c0 in rng:
            sl = slice(c0, min(len(win), c0 + settings.chunk_size))
            chunks.append(score_chunk(win.xy[sl].clone(), win.seeds[sl].clone(), ctx))
        with torch.no_grad():
            agg = aggregate(merge_chunks(chunks, (m,)), settings.best_of)[m]
        agg["seconds"] = time.perf_counter() - t0
        out["methods"][label] = agg
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "eth_ucy"))
    ap.add_argument("--out", default="results/residual_on_fit")
    ap.add_argument("--scenes", nargs="+", default=["eth", "hotel", "univ", "zara1"])
    ap.add_argument("--max-windows", type=int, default=600, help="scored windows per scene, evenly spread")
    ap.add_argument("--samples", type=int, default=2000, help="forecast particles / samples per window")
    ap.add_argument("--pieces", type=int, default=300, help="training pieces of 20 states (validation: half)")
    ap.add_argument("--epochs", type=int, default=25)
    ap.add_argument("--patience", type=int, default=5)
    ap.add_argument("--hidden", default="16,16")
    ap.add_argument("--lr", type=float, default=1e-2)
    ap.add_argument("--weight-decay", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    progress = not args.quiet

    out = Path(args.out)
    js, md = out / "residual_on_fit.json", out / "residual_on_fit.md"
    if out.exists() and not out.is_dir():
        raise SystemExit(f"--out {out} exists and is not a folder")
    if not args.overwrite and (js.exists() or md.exists()):
        raise SystemExit(f"{js} or {md} exists; pass --overwrite or choose another --out")
    out.mkdir(parents=True, exist_ok=True)

    import torch

    from navintent_torch.evaluation.benchmark.protocol import BenchmarkProtocol, make_windows, plan_scenes
    from navintent_torch.evaluation.benchmark.runner import BenchmarkConfig, fit_cv_spread
    from navintent_torch.learn.fit import FitConfig, fit_residual_on_model
    from navintent_torch.workflows.benchmark import scene_model
    from navintent_torch.workflows.fit_model import QUICK_FIT

    hidden = tuple(int(x) for x in args.hidden.split(","))
    protocol = BenchmarkProtocol()
    settings = replace(BenchmarkConfig(), n_samples=args.samples)
    plans, skipped = plan_scenes(args.data, args.scenes)
    for s, why in skipped:
        print(f"skipping scene {s}: {why}", flush=True)
    fcfg = FitConfig(
        hidden=hidden,
        lr=args.lr,
        weight_decay=args.weight_decay,
        epochs=args.epochs,
        batch_size=16,
        patience=args.patience,
        seed=args.seed,
    )
    t_start = time.perf_counter()
    res = {
        "command": "python " + " ".join([sys.argv[0]] + (argv if argv is not None else sys.argv[1:])),
        "settings": {
            "max_windows": args.max_windows,
            "samples": args.samples,
            "pieces": args.pieces,
            "val_pieces": max(1, args.pieces // 2),
            "epochs": args.epochs,
            "patience": args.patience,
            "hidden": list(hidden),
            "lr": args.lr,
            "weight_decay": args.weight_decay,
            "seed": args.seed,
            "base_fit": "scene_model('fit', plan, fit_overrides=QUICK_FIT)",
            "torch_threads": torch.get_num_threads(),
        },
        "scenes": {},
        "skipped": skipped,
    }
    for plan in plans:
        t0 = time.perf_counter()
        base = scene_model(
            "fit",
            plan,
            h=protocol.annotation_step,
            seed=settings.seed,
            progress=progress,
            fit_overrides=dict(QUICK_FIT),
        )
        t_base = time.perf_counter() - t0
        train = [p for p in plan.train_files if p.parent.name == "train"]
        val = [p for p in plan.train_files if p.parent.name == "val"]
        t1 = time.perf_counter()
        model, hist = fit_residual_on_model(
            base,
            _tracks(train),
            _tracks(val),
            window=protocol.window_len,
            episode=protocol.window_len,
            max_windows=args.pieces,
            max_val_windows=max(1, args.pieces // 2),
            seed=args.seed,
            config=fcfg,
            progress=progress,
        )
        t_res = time.perf_counter() - t1
        cv = fit_cv_spread(make_windows(plan.train_files, f"{plan.scene}-train", protocol, settings.seed), protocol)
        scores = _score(
            plan,
            {"pf (fitted)": base, "pf (fitted + residual)": model, "cv": None},
            cv,
            settings,
            protocol,
            args.max_windows,
            progress,
        )
        rf = model.info["residual_fit"]
        scores.update(
            base_fit_s=t_base,
            residual_fit_s=t_res,
            base_fingerprint=rf["base_model"]["fingerprint"],
            base=base.describe(),
            residual_fit={k: rf[k] for k in rf if k != "base_model"},
            residual_history={k: hist[k] for k in ("epoch", "train", "val", "val_online")},
            train_files=[f"train/{p.name}" for p in train],
            val_files=[f"val/{p.name}" for p in val],
        )
        res["scenes"][plan.scene] = scores
        m = scores["methods"]
        print(
            json.dumps(
                {
                    "scene": plan.scene,
                    "base_fit_s": round(t_base, 1),
                    "residual_fit_s": round(t_res, 1),
                    "losses": rf["final_losses"],
                    **{k: {kk: round(v[kk], 3) for kk in KEYS if v.get(kk) is not None} for k, v in m.items()},
                }
            ),
            flush=True,
        )
        js.write_text(json.dumps(res, indent=2))  # partial results survive an interrupted run
    labels = ["pf (fitted)", "pf (fitted + residual)", "cv"]
    avg = {}
    for lab in labels:
        avg[lab] = {}
        for k in KEYS:
            vals = [s["methods"][lab].get(k) for s in res["scenes"].values()]
            avg[lab][k] = None if not vals or any(v is None for v in vals) else sum(vals) / len(vals)
    res["average"] = avg
    res["seconds"] = time.perf_counter() - t_start
    js.write_text(json.dumps(res, indent=2))

    def f(v, d=2):
        return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{d}f}"

    lines = [
        f"`{res['command']}` ({res['seconds'] / 60:.1f} min, {torch.get_num_threads()} torch thread(s))",
        "",
        "| scene | windows | method | ADE | FDE | NLL @4.8 s | KDE-NLL | coverage90 | residual val NLL/control (base -> +res) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for scene, s in res["scenes"].items():
        fl = s["residual_fit"]["final_losses"]
        for lab in labels:
            v = s["methods"][lab]
            extra = (
                f"{f(fl['val_online_base'], 3)} -> {f(fl['val_online'], 3)} (epoch {fl['best_epoch']})"
                if lab == "pf (fitted + residual)"
                else ""
            )
            lines.append(
                f"| {scene} | {s['n_windows']} | {lab} | {f(v['ade'])} | {f(v['fde'])} | {f(v['nll_final'])} "
                f"| {f(v['kde_nll'])} | {f(v['coverage90'])} | {extra} |"
            )
    n = sum(s["n_windows"] for s in res["scenes"].values())
    for lab in labels:
        v = avg[lab]
        lines.append(
            f"| average | {n} | {lab} | {f(v['ade'])} | {f(v['fde'])} | {f(v['nll_final'])} | {f(v['kde_nll'])} "
            f"| {f(v['coverage90'])} | |"
        )
    md.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
