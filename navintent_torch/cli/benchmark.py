"""``navintent benchmark``: arguments for :func:`~navintent_torch.evaluation.benchmark.run_benchmark`."""

from __future__ import annotations

import shlex
import sys

__all__ = ["add_benchmark"]


def _ints(text: str | None, what: str):
    if text is None:
        return None
    try:
        v = int(text)
    except ValueError:
        raise ValueError(f"{what} must be an integer, got {text!r}") from None
    if v < 1:
        raise ValueError(f"{what} must be at least 1, got {v}")
    return v


def _command_line(args) -> str:
    """The command that reproduces this run (the data folder as given)."""
    parts = [
        "navintent",
        "benchmark",
        "--data",
        args.data,
        "--out",
        args.out,
        "--scenes",
        args.scenes,
        "--methods",
        args.methods,
    ]
    if any(m.startswith("pf") and m != "pf-thesis" for m in args.methods.split(",")):
        parts += ["--model", args.model]
    for opt in ("workers", "scheduler", "max_windows", "samples", "chunk_size"):
        v = getattr(args, opt)
        if v is not None:
            parts += ["--" + opt.replace("_", "-"), str(v)]
    if args.seed:
        parts += ["--seed", str(args.seed)]
    parts += [f"--{f.replace('_', '-')}" for f in ("quick", "quick_fit", "fit_balance") if getattr(args, f)]
    return " ".join(shlex.quote(p) for p in parts)


def _quick_fit() -> dict:
    from ..workflows.fit_model import QUICK_FIT

    return dict(QUICK_FIT)


def add_benchmark(sub) -> None:
    from ..utils.paths import default_data_dir

    p = sub.add_parser("benchmark", help="the standard ETH/UCY benchmark (leave one scene out), optionally on Dask")
    p.add_argument("--data", default=str(default_data_dir() / "eth_ucy"), help="the ETH/UCY folder")
    p.add_argument("--out", default="results/benchmark", help="folder for benchmark.json, benchmark.md, figures")
    p.add_argument(
        "--scenes",
        default="eth,hotel,univ,zara1,zara2",
        help="comma-separated scenes; a scene whose file is absent is skipped with a message",
    )
    p.add_argument(
        "--methods",
        default="pf,cv,cv-bank",
        help="comma-separated: pf, cv, cv-bank (constant velocity from the noise bank's "
        "velocity), and pf variants: pf-thesis (the thesis's model beside --model), "
        "pf-no-habit, pf-no-persistence, pf-no-goal-family, pf-no-proposals, pf-no-grids, pf-no-spread, pf-no-bank, pf-no-bank-noise, pf-mean-point (the fitted model "
        "with one part switched off)",
    )
    p.add_argument("--model", default="fit", help="fit (per scene, on the other scenes), thesis, or a saved model file")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", default=None, help="score on a local Dask cluster of N worker processes")
    g.add_argument("--scheduler", default=None, help="score on the Dask cluster at this address (tcp://host:8786)")
    p.add_argument("--quick", action="store_true", help="a development run: 300 samples, 60 windows per scene")
    p.add_argument(
        "--max-windows", default=None, help="score at most N windows per scene, evenly spread (not the benchmark)"
    )
    p.add_argument("--samples", default=None, help="samples per window for KDE-NLL (default 2000)")
    p.add_argument("--chunk-size", default=None, help="windows per chunk (default 128)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick-fit", action="store_true", help="with --model fit: the smaller search of fit-model --quick")
    p.add_argument(
        "--fit-balance",
        action="store_true",
        help="with --model fit: draw each fit's windows and tracks evenly from the training places "
        "(eth, hotel, univ, zara) instead of in proportion to their numbers",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an earlier benchmark.json in --out")
    p.add_argument("--quiet", action="store_true")

    def run(args):
        from dataclasses import replace

        from ..evaluation.benchmark.report import markdown_report
        from ..evaluation.benchmark.runner import BenchmarkConfig
        from ..workflows.benchmark import QUICK_SETTINGS, run_benchmark

        base = QUICK_SETTINGS if args.quick else BenchmarkConfig()
        changes = {"seed": args.seed}
        if args.samples is not None:
            changes["n_samples"] = _ints(args.samples, "--samples")
            changes["coverage_draws"] = min(base.coverage_draws, changes["n_samples"])
        if args.chunk_size is not None:
            changes["chunk_size"] = _ints(args.chunk_size, "--chunk-size")
        settings = replace(base, **changes)
        from ..evaluation.benchmark.sharding import DaskUnavailable
        from ..workflows.benchmark import ModelUnavailable

        command = _command_line(args)
        try:
            res = run_benchmark(
                args.data,
                args.out,
                [s for s in args.scenes.split(",") if s.strip()],
                [m for m in args.methods.split(",") if m.strip()],
                args.model,
                workers=_ints(args.workers, "--workers"),
                scheduler=args.scheduler,
                quick=args.quick,
                settings=settings,
                max_windows=_ints(args.max_windows, "--max-windows"),
                progress=not args.quiet,
                overwrite=args.overwrite,
                command=command,
                fit_overrides=_quick_fit() if args.quick_fit else None,
                fit_balance=args.fit_balance,
            )
        except (ModelUnavailable, DaskUnavailable) as exc:
            print(f"navintent benchmark: error: {exc}", file=sys.stderr)
            return 2
        print(markdown_report(res, command))
        print(f"wrote {args.out}/benchmark.json, benchmark.md and figures")
        return 0

    p.set_defaults(func=run)
