"""Why the PF's point forecast loses to constant velocity on people who stand (README, ETH/UCY).

    python experiments/standing_people.py --fold hotel [--windows 1500]

For the leave-one-scene-out fold of ``--fold`` (its *test* scene is never read): the quick fit of
``navintent benchmark --quick-fit`` on the other scenes' ``train/`` files, forecast on
``--windows`` evenly spread windows of their ``val/`` files (1000 particles, geometric-median or
mean point as fitted), grouped by the last observed step's speed (m/s). Per group: the windows,
ADE of the PF and of CV (m), and the mean displacement (m) at 4.8 s along the last step's direction
of the truth, the CV line and the PF point. Then the same PF with the heading of every person
slower than 0.1 m/s made unknown (the tracker's "unreliable" deviation, pi/sqrt(3), after the
fitted start-spread factor) to show whether the heading is what moves them.

Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import math

import torch

SPEED_EDGES = (0.0, 0.1, 0.3, 0.8, 1.3, math.inf)


def main(argv=None) -> int:
    from fold_validation import fold_arguments

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    fold_arguments(ap, windows=1500)
    args = ap.parse_args(argv)

    from fold_validation import fold_validation

    from navintent_torch.evaluation.benchmark.protocol import make_windows
    from navintent_torch.evaluation.benchmark.runner import (
        PF_SALT,
        BenchmarkConfig,
        cv_forecast,
        fit_cv_spread,
        observe_windows,
    )
    from navintent_torch.inference.predictions import geometric_median
    from navintent_torch.inference.rng import TrajectoryRNG

    f = fold_validation(args.data, args.fold, args.windows)
    proto, train, w, model, obs, truth = f.protocol, f.train, f.windows, f.model, f.obs, f.truth
    S = BenchmarkConfig(n_samples=1000)
    step = obs[:, -1] - obs[:, -2]
    speed = torch.linalg.vector_norm(step, dim=-1) / proto.annotation_step
    along = step / torch.linalg.vector_norm(step, dim=-1, keepdim=True).clamp(min=1e-9)

    def pf(unknown_below: float):
        """pf_forecast's body with the start heading deviation of slow people replaced."""
        states, controls, hstd = observe_windows(obs, proto)
        dtype = torch.float32
        states, controls = states.to(dtype), controls.to(dtype)
        C, n = hstd.shape
        pos = torch.full((C, n), S.position_std, dtype=torch.float64)
        std = torch.stack([pos, pos, hstd, torch.full((C, n), S.speed_std, dtype=torch.float64)], -1).to(dtype)
        rng = TrajectoryRNG(w.seeds ^ PF_SALT)
        b = model.init(states[:, 0], generator=rng, state_std=std[:, 0])
        for k in range(proto.n_obs - 1):  # time only
            b = model.update(b, states[:, k], controls[:, k], generator=rng, state_std=std[:, k])
        last = std[:, -1].clone()
        last[speed < unknown_below, 2] = math.pi / math.sqrt(3.0) / model.forecast.state_noise_scale
        preds = model.predict(
            states[:, -1],
            b,
            proto.n_pred,
            generator=rng,
            state_std=last,
            recent_xy=obs[:, -2:].to(dtype),
            recent_dt=proto.annotation_step,
            n_particles=S.n_samples,
        )
        smp = torch.stack([preds[k].states[..., :2] for k in range(1, proto.n_pred + 1)], 2)
        point = smp.mean(1) if model.forecast.point == "mean" else geometric_median(smp.transpose(1, 2))
        return point.double()

    cv_point, _ = cv_forecast(
        obs, w.seeds, fit_cv_spread(make_windows(train, "train", proto, 0), proto), proto, S.n_samples
    )
    points = {"cv": cv_point.double(), "pf": pf(0.0), "pf, unknown heading below 0.1 m/s": pf(0.1)}
    out = {"fold": args.fold, "val_windows": len(w), "fit": model.info["fit"]["chosen"], "groups": []}
    for lo, hi in zip(SPEED_EDGES, SPEED_EDGES[1:]):
        m = (speed >= lo) & (speed < hi)
        if not bool(m.any()):
            continue
        g = {
            "speed": [lo, hi if math.isfinite(hi) else None],
            "windows": int(m.sum()),
            "truth_along_at_4.8s": float(((truth[m, -1] - obs[m, -1]) * along[m]).sum(-1).mean()),
        }
        for k, p in points.items():
            g[f"ade {k}"] = float(torch.linalg.vector_norm(p[m] - truth[m], dim=-1).mean())
            g[f"along_at_4.8s {k}"] = float(((p[m, -1] - obs[m, -1]) * along[m]).sum(-1).mean())
        out["groups"].append(g)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
