"""Does the forecast's calibration depend on how a person walked? (README, "What did not help").

    python experiments/turning_coverage.py --fold hotel [--windows 1500]

For the leave-one-scene-out fold of ``--fold`` (its *test* scene is never read): the benchmark's
quick fit on the other scenes' ``train/`` files, and constant velocity with its spread fitted on
their training windows, forecast ``--windows`` evenly spread windows of their ``val/`` files (1000
samples, the benchmark's seeds and scores). The windows whose person walked (every observed step
faster than 0.3 m/s) are split into quarters by the mean absolute heading change per step over the
8 observed positions (rad) and, separately, by the mean absolute speed change per step (m/s). Per
quarter: the windows, ADE (m) and coverage90 at 4.8 s of PF and CV, the PF's NLL at 4.8 s, and the
ratio of the displacement at 4.8 s along the last observed step of the truth and of the PF's point
to that of CV's line.

Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import math

import torch


def main(argv=None) -> int:
    from fold_validation import fold_arguments

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    fold_arguments(ap, windows=1500)
    args = ap.parse_args(argv)

    from fold_validation import fold_validation

    from navintent_torch.evaluation.benchmark.protocol import make_windows
    from navintent_torch.evaluation.benchmark.runner import (
        BenchmarkConfig,
        _scores,
        cv_forecast,
        fit_cv_spread,
        pf_forecast,
    )

    f = fold_validation(args.data, args.fold, args.windows)
    S = BenchmarkConfig(n_samples=1000)
    obs, truth, w, proto = f.obs, f.truth, f.windows, f.protocol
    pf_point, pf_samples = pf_forecast(obs.float(), w.seeds, f.model, proto, S)
    cv_point, cv_samples = cv_forecast(
        obs, w.seeds, fit_cv_spread(make_windows(f.train, "train", proto, 0), proto), proto, S.n_samples
    )
    sc = {
        "pf": _scores(pf_point, pf_samples, truth, w.seeds, S),
        "cv": _scores(cv_point, cv_samples, truth, w.seeds, S),
    }
    d = obs[:, 1:] - obs[:, :-1]  # (C, 7, 2) the observed steps
    speed = torch.linalg.vector_norm(d, dim=-1) / proto.annotation_step
    ang = torch.atan2(d[..., 1], d[..., 0])
    turn = (torch.remainder(ang[:, 1:] - ang[:, :-1] + math.pi, 2 * math.pi) - math.pi).abs().mean(-1)
    pace = (speed[:, 1:] - speed[:, :-1]).abs().mean(-1)
    walking = speed.min(-1).values > 0.3
    last = d[:, -1] / torch.linalg.vector_norm(d[:, -1], dim=-1, keepdim=True).clamp(min=1e-9)

    def along(p):
        return ((p[:, -1].double() - obs[:, -1]) * last).sum(-1)

    out = {
        "fold": args.fold,
        "val_windows": len(w),
        "walking": int(walking.sum()),
        "fit": f.model.info["fit"]["chosen"],
    }
    for name, feat in (("heading change (rad / step)", turn), ("speed change (m/s / step)", pace)):
        q = torch.quantile(feat[walking], torch.tensor([0.25, 0.5, 0.75], dtype=feat.dtype))
        group = torch.bucketize(feat, q)
        rows = []
        for g in range(4):
            m = walking & (group == g)
            mn = m.numpy()
            rows.append(
                {
                    "quarter": g + 1,
                    "windows": int(m.sum()),
                    "range": [round(float(feat[m].min()), 4), round(float(feat[m].max()), 4)],
                    "ade pf": float(sc["pf"]["ade"][mn].mean()),
                    "ade cv": float(sc["cv"]["ade"][mn].mean()),
                    "coverage90 pf": float(sc["pf"]["coverage90"][mn].mean()),
                    "coverage90 cv": float(sc["cv"]["coverage90"][mn].mean()),
                    "nll@4.8s pf": float(sc["pf"]["nll_final"][mn].mean()),
                    "along truth / cv": float(along(truth)[m].mean() / along(cv_point)[m].mean()),
                    "along pf / cv": float(along(pf_point)[m].mean() / along(cv_point)[m].mean()),
                }
            )
        out[name] = rows
    print(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
