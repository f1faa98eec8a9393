"""Is a person's habit sharper or flatter than the pooled one? (README, "What did not help").

    python experiments/habit_temperature.py --fold hotel

For the leave-one-scene-out fold of ``--fold`` (its *test* scene is never read): the Markov habit
prior counted as the fit counts it (bilinear weights, pseudo-count 1) on the smoothed whole tracks
of the other scenes' ``train/`` files, tempered, ``p_k(u | c) ∝ p0(u | c)^k`` for ``k`` in a grid.
The smoothed tracks of the training and ``val/`` files are cut into pieces of 20 states (19
controls: 7 "past" as in the 8 observed states of the benchmark's window, 12 "future"). The prior
over ``k`` is fitted by EM on the training pieces; on the validation pieces, the mean
log-likelihood (nats per control) of the 12 future controls:

* under the pooled habit (``k = 1``) and under the best single ``k`` (a global temperature);
* under the mixture over ``k`` with the fitted prior (no person-level information);
* under each person's posterior over ``k`` from their own 7 past controls, updated along the
  future (a per-person temperature).

Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import math

import torch

KAPPAS = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0)


def _pieces(d, length: int = 20):
    """``(N, length, 4)`` states and ``(N, length - 1, 2)`` controls of whole pieces of padded tracks."""
    states, controls = [], []
    for b in range(d.n):  # set-up only
        n = int(d.mask[b].sum())
        for s0 in range(0, n - length + 1, length):
            states.append(d.states[b, s0 : s0 + length].double())
            controls.append(d.controls[b, s0 : s0 + length - 1].double())
    s, c = torch.stack(states), torch.stack(controls)
    ok = torch.isfinite(c).all(-1).all(-1) & torch.isfinite(s).all(-1).all(-1)
    return s[ok], c[ok]


def _step_ll(habit, kappas, states, controls):
    """``(N, T-1, K)`` log-likelihood of each control under each tempered habit, in its chain context."""
    from navintent_torch.inference.controls import control_log_likelihood

    om, ac = habit.omegas.double(), habit.accels.double()
    N, T1 = controls.shape[:2]
    prev = torch.full((N, 2), math.nan, dtype=torch.float64)
    out = []
    for t in range(T1):  # time only
        lp = habit.log_prior(states[:, t, 3], prev)  # (N, U)
        lk = torch.log_softmax(kappas[:, None, None] * lp[None], -1)  # (K, N, U)
        out.append(torch.stack([control_log_likelihood(lk[k], controls[:, t], om, ac) for k in range(len(kappas))], -1))
        prev = controls[:, t]
    return torch.stack(out, 1)


def _sequential(log_prior, ll):
    """Mean predictive log-likelihood per control of ``ll (N, T, K)`` under a belief over ``k`` that
    starts at ``log_prior (N, K)`` and is updated by each control."""
    lp, total = log_prior.clone(), 0.0
    for t in range(ll.shape[1]):  # time only
        total += float(torch.logsumexp(lp + ll[:, t], -1).sum())
        lp = torch.log_softmax(lp + ll[:, t], -1)
    return total / (ll.shape[0] * ll.shape[1])


def main(argv=None) -> int:
    from fold_validation import fold_arguments

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    fold_arguments(ap)
    ap.add_argument("--tracks", type=int, default=8000, help="at most this many training (and validation) tracks")
    args = ap.parse_args(argv)

    from fold_validation import fold_plan

    from navintent_torch.learn.habit import fit_habit
    from navintent_torch.model.habit import HabitConfig
    from navintent_torch.model.ttr import load_or_build
    from navintent_torch.model.value import QFunction
    from navintent_torch.workflows.benchmark import benchmark_habit_data

    plan = fold_plan(args.data, args.fold)
    train = [p for p in plan.train_files if p.parent.name == "train"]
    val = [p for p in plan.train_files if p.parent.name == "val"]
    hf, hv = benchmark_habit_data(train, args.tracks, 0), benchmark_habit_data(val, args.tracks, 1)
    controls = QFunction(load_or_build(progress=False), h=0.4).controls.double()
    habit = fit_habit(hf.states.double(), hf.controls.double(), hf.mask, controls, HabitConfig("markov"))
    kappas = torch.tensor(KAPPAS, dtype=torch.float64)
    tr, va = _pieces(hf), _pieces(hv)
    l_tr, l_va = _step_ll(habit, kappas, *tr), _step_ll(habit, kappas, *va)
    log_pi = torch.full((len(KAPPAS),), -math.log(len(KAPPAS)), dtype=torch.float64)
    whole = l_tr.sum(1)
    for _ in range(200):  # EM for the prior over k on the training pieces
        log_pi = torch.softmax(whole + log_pi, -1).mean(0).clamp_min(1e-300).log()
    past, future = l_va[:, :7], l_va[:, 7:]
    per_k = future.mean((0, 1))
    N = future.shape[0]
    out = {
        "fold": args.fold,
        "training_pieces": int(tr[0].shape[0]),
        "validation_pieces": N,
        "kappas": list(KAPPAS),
        "prior": [round(float(x), 4) for x in log_pi.exp()],
        "future_ll": {
            "pooled habit (k = 1)": float(per_k[KAPPAS.index(1.0)]),
            "best global k": {"k": KAPPAS[int(per_k.argmax())], "ll": float(per_k.max())},
            "mixture over k, fitted prior": _sequential(log_pi.expand(N, -1), future),
            "per-person k from the 7 past controls": _sequential(torch.log_softmax(past.sum(1) + log_pi, -1), future),
        },
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
