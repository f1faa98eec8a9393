"""Timing of ``navintent benchmark``: in-process against a local 2-worker Dask cluster, same windows.

    python experiments/benchmark_timing.py --data ../shared/data/eth_ucy --max-windows 100 \\
        --out results/benchmark_timing.json [--samples 2000] [--model thesis|fit|FILE] [--quick-fit] [--workers 2]

Runs the benchmark (pf and cv, the given sample count) on the same evenly spread windows of every
scene twice: in this process (torch's threads), then on a local Dask cluster of ``--workers``
single-threaded processes, and prints (and writes) JSON: wall time, windows/s, the worker seconds
by phase (front end, filter, forecast, metrics, cv), the Dask run's overhead against the
in-process run (cluster start included and excluded), and whether both gave identical numbers.
The whole benchmark's time is extrapolated from the in-process windows/s and the full window
counts. Where the machine is shared, say so next to the figures (the JSON records the load).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "eth_ucy"))
    ap.add_argument("--max-windows", type=int, default=100)
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--model", default="thesis")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--quick-fit", action="store_true", help="with --model fit: the smaller search of fit-model --quick"
    )
    ap.add_argument("--out", default="results/benchmark_timing.json")
    args = ap.parse_args(argv)

    from navintent_torch.evaluation.benchmark import BenchmarkConfig
    from navintent_torch.workflows.benchmark import run_benchmark

    st = replace(BenchmarkConfig(), n_samples=args.samples)
    runs = {}
    for name, kw in (("in_process", {}), (f"dask_{args.workers}_workers", {"workers": args.workers})):
        print(f"== {name}", flush=True)
        from navintent_torch.workflows.fit_model import QUICK_FIT

        runs[name] = run_benchmark(
            args.data,
            None,
            None,
            ["pf", "cv"],
            args.model,
            settings=st,
            max_windows=args.max_windows,
            progress=True,
            fit_overrides=QUICK_FIT if args.quick_fit else None,
            **kw,
        )
    a, b = runs.values()
    same = all(a["scenes"][s]["methods"] == b["scenes"][s]["methods"] for s in a["scenes"])
    full = sum(s["n_windows_protocol"] for s in a["scenes"].values())

    def summary(r):
        t = r["timing"]
        return {
            "seconds_total": r["seconds"],
            "scoring_wall_s": t["scoring_wall_s"],
            "cluster_start_s": t["cluster_start_s"],
            "windows": t["windows"],
            "windows_per_s": t["windows_per_s"],
            "worker_seconds_by_phase": t["worker_seconds_by_phase"],
            "worker_cpu_s": t["worker_cpu_s"],
            "cpu_s_per_window": t["cpu_s_per_window"],
            "executor": r["executor"],
            "load_average": [r["machine"].get("load_average_at_start"), r["machine"].get("load_average_at_end")],
        }

    out = {
        "samples": args.samples,
        "model": args.model,
        "max_windows_per_scene": args.max_windows,
        "runs": {k: summary(v) for k, v in runs.items()},
        "dask_over_in_process_scoring": b["timing"]["scoring_wall_s"] / a["timing"]["scoring_wall_s"],
        "dask_over_in_process_with_cluster_start": (b["timing"]["scoring_wall_s"] + b["timing"]["cluster_start_s"])
        / a["timing"]["scoring_wall_s"],
        "identical_numbers": same,
        "full_benchmark_windows": full,
        "full_benchmark_s_extrapolated_in_process": full / a["timing"]["windows_per_s"],
        "full_benchmark_cpu_s_extrapolated": full * a["timing"]["cpu_s_per_window"],
        "machine": a["machine"],
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps(out, indent=1))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
