"""Paths of synthetic people under several optimalities beta, same start and goal (like the thesis's Fig. 5.1).

    python experiments/fig_beta_paths.py --out results/synthetic [--preset default|small]
        [--betas 0.1,1,10,100] [--gamma 0.99] [--samples 5] [--seed 0]
        [--start 1,1,0,0] [--goal 7,6,1.5708] [--t-max 20]

For each beta, ``--samples`` trajectories are sampled from the Boltzmann policy
(:func:`navintent_torch.data.synthetic.simulate`, arrival within 0.3 m of the goal position, at most
``--t-max`` s); the optimal path is the greedy arg-max of Q (the limit beta -> infinity; for
any gamma it is the arg-min of the next state's TTR), stepped until the same arrival test.
One panel per beta with its samples and the optimal path.

Writes ``OUT/fig_beta_paths.png`` and ``OUT/fig_beta_paths.json`` (path lengths, arrivals and
arrival times per beta; the optimal path's length and arrival time next to the table's TTR of
the start, which is to the goal pose *at rest*, so a stricter target than the 0.3 m position test).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from navintent_torch.data.synthetic import simulate
from navintent_torch.model.dynamics import step
from navintent_torch.model.policy import BoltzmannPolicy
from navintent_torch.model.ttr import PRESETS, load_or_build
from navintent_torch.model.value import QFunction, to_goal_frame
from navintent_torch.utils.plotting import make_figure, save_figure

__all__ = ["greedy_path", "path_lengths", "main"]

ARRIVE_RADIUS = 0.3


def _floats(text: str, n: int | None, name: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError as exc:
        raise SystemExit(f"--{name} must be comma-separated numbers, got {text!r}") from exc
    if n is not None and len(vals) != n:
        raise SystemExit(f"--{name} needs {n} numbers, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise SystemExit(f"--{name} must be finite, got {text!r}")
    return vals


def greedy_path(
    q: QFunction, start: torch.Tensor, goal: torch.Tensor, t_max: float, arrive_radius: float = ARRIVE_RADIUS
) -> tuple[torch.Tensor, bool]:
    """The greedy path ``u_t = argmax_u Q(z_t, u)`` (ties: the first control) from ``start (4,)`` to
    ``goal (3,)`` until the position is within ``arrive_radius`` m of the goal or ``t_max`` s pass.

    Returns:
        ``(states (T+1, 4), arrived)``.
    """
    z = start[None]
    g = goal[None]
    path = [z]
    arrived = False
    with torch.no_grad():
        for _ in range(int(round(t_max / q.h))):
            if float(to_goal_frame(z, g)[0, :2].norm()) <= arrive_radius:
                arrived = True
                break
            u = q.ttr_next(z, g).argmin(-1)  # argmax Q: Q decreases with the TTR for every gamma
            z = step(z, q.controls[u], q.h)
            path.append(z)
        else:
            arrived = float(to_goal_frame(z, g)[0, :2].norm()) <= arrive_radius
    return torch.cat(path, 0), arrived


def path_lengths(states: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Travelled distance (m) ``(B,)`` of padded paths ``states (B, T+1, 4)`` with ``lengths (B,)`` steps."""
    seg = (states[:, 1:, :2] - states[:, :-1, :2]).norm(dim=-1)  # (B, T)
    valid = torch.arange(seg.shape[1])[None, :] < lengths[:, None]
    return (seg * valid).sum(1)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--preset", default="default", choices=sorted(PRESETS))
    ap.add_argument("--betas", default="0.1,1,10,100")
    ap.add_argument("--gamma", type=float, default=0.99)
    ap.add_argument("--samples", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", default="1,1,0,0", help="x, y (m), theta (rad), v (m/s)")
    ap.add_argument("--goal", default="7,6,1.5708", help="x, y (m), theta (rad)")
    ap.add_argument("--t-max", type=float, default=20.0)
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    betas = _floats(args.betas, None, "betas")
    start_l = _floats(args.start, 4, "start")
    goal_l = _floats(args.goal, 3, "goal")
    if args.samples < 1:
        raise SystemExit("--samples must be positive")
    t0 = time.perf_counter()
    table = load_or_build(PRESETS[args.preset], progress=not args.no_progress)
    q = QFunction(table)
    policy = BoltzmannPolicy(q)
    dtype = q.controls.dtype
    start = torch.tensor(start_l, dtype=dtype)
    goal = torch.tensor(goal_l, dtype=dtype)
    S, nb = args.samples, len(betas)
    beta_per = torch.tensor(betas, dtype=dtype).repeat_interleave(S)
    batch = simulate(
        policy,
        start.expand(nb * S, 4),
        goal.expand(nb * S, 3),
        beta_per,
        args.gamma,
        t_max=args.t_max,
        generator=args.seed,
        arrive_radius=ARRIVE_RADIUS,
        progress=not args.no_progress,
    )
    lens = path_lengths(batch.states, batch.lengths)
    opt, opt_arrived = greedy_path(q, start, goal, args.t_max)
    opt_len = float(path_lengths(opt[None], torch.tensor([opt.shape[0] - 1]))[0])
    ttr_start = float(table(to_goal_frame(start[None], goal[None]))[0])
    h = batch.h

    per_beta = {}
    for i, beta in enumerate(betas):
        sl = slice(i * S, (i + 1) * S)
        arr = batch.arrived[sl]
        times = [round(float(n) * h, 6) if a else None for n, a in zip(batch.lengths[sl].tolist(), arr.tolist())]
        at = [t for t in times if t is not None]
        per_beta[f"{beta:g}"] = {
            "beta": beta,
            "samples": S,
            "arrived": arr.tolist(),
            "arrival_share": float(arr.double().mean()),
            "arrival_times_s": times,
            "mean_arrival_time_s": float(np.mean(at)) if at else None,
            "path_lengths_m": [round(float(v), 4) for v in lens[sl]],
            "mean_path_length_m": float(lens[sl].double().mean()),
            "final_distance_m": [round(float(v), 4) for v in (batch.states[sl, -1, :2] - goal[:2]).norm(dim=-1)],
        }
    result = {
        "preset": args.preset,
        "table_key": PRESETS[args.preset].key(),
        "gamma": args.gamma,
        "seed": args.seed,
        "start": start_l,
        "goal": goal_l,
        "t_max_s": args.t_max,
        "h": h,
        "arrive_radius_m": ARRIVE_RADIUS,
        "straight_line_m": float((goal[:2] - start[:2]).norm()),
        "optimal": {
            "arrived": bool(opt_arrived),
            "arrival_time_s": round((opt.shape[0] - 1) * h, 6) if opt_arrived else None,
            "steps": int(opt.shape[0] - 1),
            "path_length_m": opt_len,
            "ttr_start_s": ttr_start,
        },
        "betas": per_beta,
        "command": "python experiments/fig_beta_paths.py " + " ".join(sys.argv[1:] if argv is None else argv),
    }

    fig, axes = make_figure(1, nb, figsize=(4.2 * nb, 4.4))
    axes = np.atleast_1d(axes)
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]
    o = opt[:, :2].numpy()
    for i, (beta, ax) in enumerate(zip(betas, axes)):
        for j in range(S):
            b = i * S + j
            p = batch.states[b, : int(batch.lengths[b]) + 1, :2].numpy()
            ax.plot(
                p[:, 0],
                p[:, 1],
                "-",
                color=colors[i % len(colors)],
                lw=1.0,
                alpha=0.8,
                label="samples" if j == 0 else None,
            )
        ax.plot(o[:, 0], o[:, 1], "--", color="black", lw=2, label="optimal (greedy)")
        for pose, col, lab in ((start_l, "tab:green", "start"), (goal_l, "magenta", "goal")):
            ax.plot(
                [pose[0]],
                [pose[1]],
                "o" if lab == "start" else "*",
                ms=9 if lab == "start" else 14,
                color=col,
                mec="black",
                label=lab,
                zorder=5,
            )
            ax.quiver(
                [pose[0]],
                [pose[1]],
                [math.cos(pose[2])],
                [math.sin(pose[2])],
                angles="xy",
                scale_units="xy",
                scale=1.5,
                color=col,
                zorder=5,
            )
        pb = per_beta[f"{beta:g}"]
        ax.set_title(
            f"β = {beta:g}: {100 * pb['arrival_share']:.0f}% arrive, mean path {pb['mean_path_length_m']:.1f} m"
        )
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(
        f"Boltzmann paths from the same start to the same goal (γ = {args.gamma:g}, h = {h:g} s, "
        f"{S} samples per β, at most {args.t_max:g} s); optimal path {opt_len:.1f} m "
        f"in {result['optimal']['steps'] * h:.1f} s"
    )
    out = Path(args.out)
    png = save_figure(fig, out / "fig_beta_paths.png")
    result["figure"] = str(png)
    result["seconds"] = time.perf_counter() - t0
    (out / "fig_beta_paths.json").write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("optimal", "straight_line_m", "seconds")}, indent=2))
    for k, v in per_beta.items():
        print(
            f"beta={k}: arrived {v['arrival_share']:.0%}, mean arrival {v['mean_arrival_time_s']}, "
            f"mean path {v['mean_path_length_m']:.2f} m"
        )
    return result


if __name__ == "__main__":
    main()
