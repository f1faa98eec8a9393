"""TTR accuracy-cost benchmark: build time, peak memory, grid size and errors against
the grid-free reference (shared/reference/ttr_reference.json), for the coarse,
default and fine table settings.

    python experiments/ttr_benchmark.py [--presets coarse,default,fine] [--out results/ttr_benchmark.json]

Each preset is built in a fresh subprocess (no cache) so that its peak memory is its own.
Prints the JSON and writes it (and a Markdown table beside it) to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
from pathlib import Path


def _one(preset: str) -> dict:
    import torch

    from navintent_torch.model.ttr import PRESETS, TTRTable
    from navintent_torch.model.ttr_reference import reference_errors

    s = PRESETS[preset]
    table = TTRTable.build(s, progress=True)
    errs = reference_errors(table)
    return {
        "preset": preset,
        "grid": {
            "n_theta": s.n_theta,
            "n_v": s.n_v,
            "n_x": s.n_xy,
            "n_y": s.n_xy,
            "nodes": s.n_theta * s.n_v * s.n_xy**2,
            "dt": s.dt,
            "min_xy_spacing_m": s.x_axis.min_spacing(),
        },
        "build_seconds": table.build_info["seconds"],
        "sweeps": table.build_info["sweeps"],
        "converged": table.build_info["converged"],
        "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "threads": torch.get_num_threads(),
        **errs,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="coarse,default,fine")
    ap.add_argument("--out", default="results/ttr_benchmark.json")
    ap.add_argument("--_one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._one:
        print("RESULT " + json.dumps(_one(args._one)))
        return 0
    import torch

    rows = []
    for preset in args.presets.split(","):
        proc = subprocess.run([sys.executable, __file__, "--_one", preset], capture_output=True, text=True)
        line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode != 0 or not line:
            raise SystemExit(f"preset {preset} failed:\n{proc.stderr[-3000:]}")
        rows.append(json.loads(line[-1][len("RESULT ") :]))
    out = {
        "machine": {
            "cores": os.cpu_count(),
            "torch": torch.__version__,
            "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
            "load_average_1min_at_end": os.getloadavg()[0],
        },
        "targets": {
            "mae_s": 0.25,
            "max_abs_s": 0.5,
            "rotation_s": 0.1,
            "lower_bound_violation_s": 0.05,
            "default_build_s": 300,
            "default_peak_memory_mb": 4096,
        },
        "results": rows,
    }
    text = json.dumps(out, indent=2)
    print(text)
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    md = [
        "| preset | grid (theta x v x x x y) | build (s) | peak mem (MB) | MAE (s) | max err (s) | rotation err (s) | worst lower-bound violation (s) | mirror asymmetry (s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        g = r["grid"]
        md.append(
            f"| {r['preset']} | {g['n_theta']} x {g['n_v']} x {g['n_x']} x {g['n_y']} | {r['build_seconds']:.0f} | "
            f"{r['peak_memory_mb']:.0f} | {r['mae']:.3f} | {r['max_abs']:.3f} | {r['rotation_max_abs']:.3f} | "
            f"{r['lower_bound_violation']:.3f} | {r['mirror_symmetry_max']:.1e} |"
        )
    path.with_suffix(".md").write_text("\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
