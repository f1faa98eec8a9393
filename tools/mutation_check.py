#!/usr/bin/env python
"""Mutation check: does the test suite notice small, meaningful bugs in the core code?

Each mutation is one textual edit of one file of the package (``old`` -> ``new``, ``old`` must occur
exactly once) with the tests that ought to notice it. The script copies the working tree (git's
tracked files and the untracked ones it does not ignore) to a temporary folder once, and for each
mutation applies the edit there, runs those tests (``python -m pytest``, with a time limit), records
whether they failed ("caught") or passed ("survived"), and restores the file. The real ``shared/``
folder is linked next to the copy, so tests that need the data or the reference file run as they do
here. Tables are cached in a temporary ``NAVINTENT_CACHE`` seeded with this checkout's cached tables;
a solver mutation builds its own table (the cache key carries the solver's fingerprint), a kernel
mutation its own build of the kernels (in a temporary ``TORCH_EXTENSIONS_DIR``). Before the
mutations, each distinct set of tests runs once unmutated, and must pass.

``--fused both`` runs every mutation with the fused kernels on and with ``NAVINTENT_FUSED=0``; a
kernel mutation is run with the kernels on only (off, the kernels are not used). The issue's five
mutations (issue 17) run without ``-x``, so that every test they break is listed.

Usage (prints JSON; ``--out`` also writes it)::

    python tools/mutation_check.py --out results/mutations.json              # every mutation, kernels on
    python tools/mutation_check.py --issue --fused both --out results/mutations_issue.json
    python tools/mutation_check.py --issue --repo /path/to/other/checkout    # the same edits elsewhere
    python tools/mutation_check.py --list
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm.auto import tqdm

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    """One edit of one file and the tests that should notice it.

    Attributes:
        name: short identifier.
        file: path relative to the repository root.
        old, new: the text replaced (exactly one occurrence of ``old``) and its replacement.
        tests: pytest arguments (files or node ids, relative to the repository root).
        issue: the number of the mutation in issue 17's list, or ``None`` for the others.
        note: what the mutation means.
    """

    name: str
    file: str
    old: str
    new: str
    tests: tuple[str, ...]
    issue: int | None = None
    note: str = ""

    @property
    def kernel(self) -> bool:
        return self.file.endswith(".cpp")


T_FILTER = "tests/inference/test_filter.py"
T_PREDICT = "tests/inference/test_predict.py"
T_TTR = "tests/model/test_ttr.py"
T_FUSED = "tests/kernels/test_fused.py"
P = "navintent_torch/"

MUTATIONS: tuple[Mutation, ...] = (
    # -- the five of issue 17 ------------------------------------------------------------------
    Mutation(
        "nll-coverage-one-step-early",
        P + "evaluation/harness.py",
        "        true_xy = truth[:, t + k, :2]\n        sub = _subset(pred, ok)",
        "        true_xy = truth[:, t + k - 1, :2]\n        sub = _subset(pred, ok)",
        ("tests/evaluation/test_evaluate.py",),
        1,
        "the harness scores NLL and coverage against truth[t + k - 1]",
    ),
    Mutation(
        "resampling-trigger-inverted",
        P + "inference/filter.py",
        "need = ess < cfg.ess_fraction * G",
        "need = ess > cfg.ess_fraction * G",
        (T_FILTER, T_FUSED),
        2,
        "resample when the ESS is above the threshold instead of below",
    ),
    Mutation(
        "pf-beta-gamma-swapped",
        P + "inference/predict.py",
        '    b_idx = torch.div(hyp, Ng, rounding_mode="floor") % Nb\n    c_idx = hyp % Ng',
        '    b_idx = hyp % Nb\n    c_idx = torch.div(hyp, Nb, rounding_mode="floor") % Ng',
        (T_PREDICT,),
        3,
        "the PF decodes the flattened hypothesis index with beta and gamma mixed up",
    ),
    Mutation(
        "solver-turns-the-wrong-way",
        P + "model/ttr_solver.py",
        "    th = th0[..., None] + omega * tq\n",
        "    th = th0[..., None] - omega * tq\n",
        (T_TTR,),
        4,
        "a sign flip in the solver's segment paths (headings turn the wrong way)",
    ),
    Mutation(
        "bayes-step-without-normalizer",
        P + "inference/filter.py",
        "            ll = x_obs[0] - log_z\n",
        "            ll = x_obs[0]\n",
        (T_FILTER,),
        5,
        "the tensor Bayes step forgets log Z for index controls",
    ),
    # -- policy and value ------------------------------------------------------------------------
    Mutation(
        "advantage-discount-off-by-one",
        P + "model/policy.py",
        "torch.exp((tmin / h + 1.0) * lg)",
        "torch.exp((tmin / h) * lg)",
        ("tests/model/test_policy.py",),
        None,
        "gamma^K* instead of gamma^(K*+1) in the advantages",
    ),
    Mutation(
        "goal-frame-rotation-sign",
        P + "model/value.py",
        "    ly = -s * dx + c * dy\n",
        "    ly = s * dx + c * dy\n",
        ("tests/model/test_value.py",),
        None,
        "to_goal_frame rotates y the wrong way",
    ),
    Mutation(
        "discount-count-off-by-one",
        P + "model/value.py",
        "    k1 = ttr / h + 1.0\n",
        "    k1 = ttr / h\n",
        ("tests/model/test_value.py",),
        None,
        "discounted_cost sums K instead of K + 1 steps",
    ),
    Mutation(
        "successor-frame-sign",
        P + "model/value.py",
        "        ly = c * dy - s * dx + hv * torch.sin(lth)\n",
        "        ly = c * dy + s * dx + hv * torch.sin(lth)\n",
        ("tests/model/test_value.py",),
        None,
        "ttr_next moves the successors into the goal frame wrongly",
    ),
    Mutation(
        "euler-step-uses-new-heading",
        P + "model/dynamics.py",
        "    nx = x + h * v * torch.cos(th)\n",
        "    nx = x + h * v * torch.cos(th + h * w)\n",
        ("tests/model/test_dynamics.py",),
        None,
        "semi-implicit Euler in x (the model is explicit Euler)",
    ),
    # -- TTR table ---------------------------------------------------------------------------------
    Mutation(
        "table-10-percent-high",
        P + "model/ttr.py",
        '        self.register_buffer("values", values)',
        '        self.register_buffer("values", values * 1.1)',
        (T_TTR,),
        None,
        "every TTR value 10 % too large",
    ),
    Mutation(
        "table-10-percent-low",
        P + "model/ttr.py",
        '        self.register_buffer("values", values)',
        '        self.register_buffer("values", values * 0.9)',
        (T_TTR,),
        None,
        "every TTR value 10 % too small",
    ),
    Mutation(
        "lookup-outside-grid-scale",
        P + "model/ttr.py",
        "extra_d = torch.hypot(xy[0] - xyc[0], xy[1] - xyc[1]).div_(s.v_max)",
        "extra_d = torch.hypot(xy[0] - xyc[0], xy[1] - xyc[1]).mul_(s.v_max)",
        (T_TTR,),
        None,
        "outside the grid, distance times v_max instead of over it",
    ),
    Mutation(
        "solver-hit-time-coarse",
        P + "model/ttr_solver.py",
        "        t_hit = t0 + frac * (t1 - t0)\n",
        "        t_hit = t1\n",
        (T_TTR,),
        None,
        "the exact target test's hitting time rounded up to the next sample",
    ),
    Mutation(
        "solver-no-exact-target-test",
        P + "model/ttr_solver.py",
        "near_idx = near.nonzero() if m <= s.hit_multiple_max else near_idx_empty",
        "near_idx = near_idx_empty",
        (T_TTR,),
        None,
        "no exact target test along the segments",
    ),
    # -- filter, controls, resampling -------------------------------------------------------------
    Mutation(
        "zeta-smoothing-weights-swapped",
        P + "inference/filter.py",
        "zeta = (1.0 - cfg.zeta_smoothing) * belief.zeta + cfg.zeta_smoothing * zeta_now",
        "zeta = cfg.zeta_smoothing * belief.zeta + (1.0 - cfg.zeta_smoothing) * zeta_now",
        (T_FILTER,),
        None,
        "the moving average weighs the old value by alpha",
    ),
    Mutation(
        "walk-heading-not-wrapped",
        P + "inference/filter.py",
        "new = replace(new, goals=torch.cat([g[..., :2], wrap_angle(g[..., 2:])], -1))",
        "new = replace(new, goals=g)",
        (T_FILTER,),
        None,
        "the goal walk leaves headings outside [-pi, pi)",
    ),
    Mutation(
        "redraw-keeps-the-posterior",
        P + "inference/filter.py",
        "                    log_w=self.prior_log_w(B, G, dtype, device),\n",
        "                    log_w=new.log_w,\n",
        (T_FILTER,),
        None,
        "a re-draw keeps the old particles' weights instead of the prior",
    ),
    Mutation(
        "resampled-conditionals-not-normalized",
        P + "inference/resampling.py",
        "cond = torch.where(finite, belief.log_w - log_m[..., None, None], torch.zeros_like(belief.log_w))",
        "cond = torch.where(finite, belief.log_w, torch.zeros_like(belief.log_w))",
        (T_FILTER,),
        None,
        "resampled particles carry the joint, not the conditional, weights",
    ),
    Mutation(
        "control-corners-swapped",
        P + "model/control_grid.py",
        "idx = torch.stack([i0 * Na + j0, i0 * Na + j1, i1 * Na + j0, i1 * Na + j1], -1)",
        "idx = torch.stack([i0 * Na + j1, i0 * Na + j0, i1 * Na + j0, i1 * Na + j1], -1)",
        (T_FILTER,),
        None,
        "bilinear control weights on the wrong corners",
    ),
    # -- forecasts -----------------------------------------------------------------------------------
    Mutation(
        "bf-pruned-not-renormalized",
        P + "inference/predict.py",
        "            marg = marg - torch.logsumexp(marg, -1, keepdim=True)\n",
        "",
        (T_PREDICT,),
        None,
        "pruned BF sequences keep their unnormalized weights",
    ),
    Mutation(
        "pf-start-noise-variance",
        P + "inference/predict.py",
        "z = z + state_std.to(dtype)[:, None, :] * eps",
        "z = z + state_std.to(dtype)[:, None, :] ** 2 * eps",
        (T_PREDICT,),
        None,
        "the PF starts with the variance as a standard deviation",
    ),
    # -- metrics, smoothing, baselines -------------------------------------------------------------
    Mutation(
        "kde-bandwidth-exponent",
        P + "evaluation/metrics.py",
        "n_eff.pow(-1.0 / 3.0)",
        "n_eff.pow(-1.0 / 6.0)",
        ("tests/evaluation/test_metrics.py",),
        None,
        "Scott's factor on the covariance taken as the std's",
    ),
    Mutation(
        "chi2-quantile-halved",
        P + "evaluation/metrics.py",
        "return -2.0 * math.log1p(-_check_level(level))",
        "return -math.log1p(-_check_level(level))",
        ("tests/evaluation/test_metrics.py",),
        None,
        "the Gaussian HDR threshold half the chi-square quantile",
    ),
    Mutation(
        "grid-density-area-sign",
        P + "evaluation/metrics.py",
        "log_dens = log_cell - math.log(prediction.cell_area)",
        "log_dens = log_cell + math.log(prediction.cell_area)",
        ("tests/evaluation/test_metrics.py",),
        None,
        "grid NLL multiplies by the cell area instead of dividing",
    ),
    Mutation(
        "rts-gain-not-transposed",
        P + "data/kalman.py",
        "xs = xf_all[k] + (xs - xp_all[k + 1]) @ C.mT",
        "xs = xf_all[k] + (xs - xp_all[k + 1]) @ C",
        ("tests/data/test_kalman.py",),
        None,
        "the RTS backward pass applies the gain untransposed",
    ),
    Mutation(
        "cv-covariance-cross-term",
        P + "baselines/cv.py",
        "cxy = (vp - vq) * c * s",
        "cxy = (vq - vp) * c * s",
        ("tests/baselines/test_cv.py",),
        None,
        "the CV covariance rotated the wrong way",
    ),
    Mutation(
        "waca-interpolation-weights-swapped",
        P + "baselines/waca.py",
        "w0, w1 = torch.log1p(-lam), torch.log(lam)",
        "w0, w1 = torch.log(lam), torch.log1p(-lam)",
        ("tests/baselines/test_waca.py",),
        None,
        "WA-CA's heading interpolation weights on the wrong neighbours",
    ),
    # -- fused kernels -------------------------------------------------------------------------------
    Mutation(
        "kernel-posterior-sign",
        P + "kernels/fused_kernels.cpp",
        "const V pv = vload<T>(&lw[r]) + vload<T>(&res[r]);",
        "const V pv = vload<T>(&lw[r]) - vload<T>(&res[r]);",
        (T_FUSED, T_FILTER),
        None,
        "the fused Bayes step divides by the likelihood",
    ),
    Mutation(
        "kernel-ess-drops-a-hypothesis",
        P + "kernels/fused_kernels.cpp",
        "for (int64_t q = 0; q < H; ++q) mg += (double)wpost[g * H + q];",
        "for (int64_t q = 0; q + 1 < H; ++q) mg += (double)wpost[g * H + q];",
        (T_FUSED, T_FILTER),
        None,
        "the fused ESS leaves one (beta, gamma) cell out of the goal marginal",
    ),
    Mutation(
        "kernel-lookup-outside-grid",
        P + "kernels/fused_kernels.cpp",
        "const double extra_d = std::hypot(x - xc, y - yc) / g.vmax;",
        "const double extra_d = std::hypot(x - xc, y - yc) * g.vmax;",
        (T_FUSED,),
        None,
        "the fused look-up's continuation outside the grid",
    ),
    # -- the residual on a fitted model --------------------------------------------------------------
    Mutation(
        "residual-fit-drops-the-habit",
        P + "learn/fit.py",
        "    base = BoltzmannPolicy(policy.q, habit=policy.habit)\n",
        "    base = BoltzmannPolicy(policy.q)\n",
        ("tests/learn/test_residual_model.py",),
        None,
        "the residual's objective forgets the base's habit prior",
    ),
    Mutation(
        "residual-model-drops-the-habit",
        P + "learn/residual_model.py",
        "rp = ResidualPolicy(pol.q, residual, info=info, habit=pol.habit)",
        "rp = ResidualPolicy(pol.q, residual, info=info)",
        ("tests/learn/test_residual_model.py",),
        None,
        "the combined model runs without the base's habit prior",
    ),
    Mutation(
        "fingerprint-ignores-the-filter",
        P + "learn/residual_model.py",
        '        "filter": _jsonable(asdict(model.config)),\n',
        "",
        ("tests/learn/test_residual_model.py",),
        None,
        "a residual loads onto a base with other filter settings",
    ),
    Mutation(
        "residual-windows-restart-the-habit",
        P + "learn/windows.py",
        "        wp[i, : L - 1] = last[b, s0 : e - 1]\n",
        "",
        ("tests/learn/test_residual_model.py",),
        None,
        "the habit's previous control is lost at window starts",
    ),
    # -- the habit's persistence ---------------------------------------------------------------------
    Mutation(
        "persistence-mixes-the-wrong-way",
        P + "model/habit.py",
        "p = torch.cat([lam * p[:, :-1] + (1.0 - lam) * p[:, -1:], p[:, -1:]], 1)",
        "p = torch.cat([(1.0 - lam) * p[:, :-1] + lam * p[:, -1:], p[:, -1:]], 1)",
        ("tests/model/test_habit.py",),
        None,
        "persistence lambda weighs the marginal instead of the chain",
    ),
    Mutation(
        "checkpoint-saves-the-mixed-habit",
        P + "learn/model_checkpoints.py",
        '            "log_table": pol.habit.chain_log_table.detach().cpu().double(),\n',
        '            "log_table": pol.habit.log_table.detach().cpu().double(),\n',
        ("tests/learn/test_fit_model.py::test_checkpoint_round_trip",),
        None,
        "a saved persistent habit is mixed twice when loaded",
    ),
    Mutation(
        "fit-skips-the-persistence",
        P + "learn/fit_model.py",
        "            if lam != mhs.persistence:\n",
        "            if False:\n",
        ("tests/learn/test_fit_model.py::test_fit_never_worse_than_its_start",),
        None,
        "step 6 never tries another persistence",
    ),
    # -- the habit's EM, the cell jitter, the spread's passes ------------------------------------------
    Mutation(
        "habit-em-ignores-the-table",
        P + "learn/habit.py",
        "    wm = w if log_table is None else _responsibilities(w, lt[flat])\n",
        "    wm = w\n",
        ("tests/learn/test_fit_model.py",),
        None,
        "an EM step shares a control by the weights alone",
    ),
    Mutation(
        "cell-jitter-is-uniform",
        P + "inference/predict.py",
        "cj = ((cn[..., 0::2] - cn[..., 1::2]) * grid_spacing(controls))",
        "cj = ((cn[..., 0::2] - 0.5) * grid_spacing(controls))",
        ("tests/inference/test_predict.py",),
        None,
        "the cell jitter is a uniform offset instead of the hat",
    ),
    Mutation(
        "spread-search-stops-after-one-pass",
        P + "learn/fit_model.py",
        "            if spread == at_start:\n                break\n",
        "            break\n",
        ("tests/learn/test_fit_model.py::test_the_spread_search_runs_until_a_pass_changes_nothing",),
        None,
        "the spread's coordinate ascent stops after one pass",
    ),
    Mutation(
        "coverage-bin-ignores-the-standard-error",
        P + "learn/fit_model.py",
        "    return max(cfg.coverage_tolerance, cfg.coverage_se_factor * se)\n",
        "    return cfg.coverage_tolerance\n",
        (
            "tests/learn/test_fit_model.py::test_coverage_bin_is_the_larger_of_the_tolerance_and_the_standard_error",
            "tests/learn/test_fit_model.py::test_a_coverage_difference_within_the_standard_error_leaves_it_to_the_nll",
        ),
        None,
        "the coverage band's misses are compared in the fixed tolerance's bins, not the standard error's",
    ),
    Mutation(
        "forecast-score-counts-no-windows",
        P + "learn/fit_model.py",
        '    n = min((k for H, k in r["n"].items() if r["coverage90"].get(H) is not None), default=0)\n',
        "    n = 0\n",
        ("tests/learn/test_fit_model.py::test_the_forecast_score_counts_its_validation_windows",),
        None,
        "the validation forecast's count of predictions (the standard error's n) is lost",
    ),
    Mutation(
        "pf-samples-in-ancestor-order",
        P + "evaluation/benchmark/runner.py",
        "    samples = shuffle_samples(samples, seeds)\n",
        "",
        ("tests/evaluation/benchmark/test_benchmark_runner.py::test_pf_forecast_returns_its_samples_shuffled",),
        None,
        "the benchmark scores the PF's samples in the order resampling left them",
    ),
    Mutation(
        "noise-bank-ignores-the-positions",
        P + "inference/noise_bank.py",
        "    log_post = ll + settings.prior(device=dev)[None]\n",
        "    log_post = 0 * ll + settings.prior(device=dev)[None]\n",
        ("tests/inference/test_noise_bank.py",),
        None,
        "the noise bank's posterior over its hypotheses is the prior, whatever the positions",
    ),
    Mutation(
        "noise-bank-velocity-prior-ignored",
        P + "inference/noise_bank.py",
        "    P0[:, 0, 0], P0[:, 1, 1] = R, settings.velocity_std**2\n",
        "    P0[:, 0, 0], P0[:, 1, 1] = R, 1.0\n",
        ("tests/inference/test_noise_bank.py::test_each_hypothesis_is_the_joint_gaussian",),
        None,
        "the bank's filters start with a unit velocity variance instead of velocity_std's",
    ),
    Mutation(
        "noise-bank-draws-without-covariance",
        P + "inference/noise_bank.py",
        '        pv = mean + torch.einsum("bnij,bnja->bnai", L, e)  # (B, n, axis, (p, v))\n',
        "        pv = mean + e.transpose(-1, -2)  # (B, n, axis, (p, v))\n",
        ("tests/inference/test_noise_bank.py::test_sample_states_moments_and_batch",),
        None,
        "the bank's start draws use unit normals instead of each hypothesis's covariance",
    ),
    Mutation(
        "noise-bank-start-not-used",
        P + "inference/human_model.py",
        "            start_particles=starts,\n",
        "            start_particles=None,\n",
        ("tests/inference/test_noise_bank.py::test_noise_bank_forecast_start",),
        None,
        "a model with start='noise_bank' draws the bank's starts and then forecasts from the states passed",
    ),
    Mutation(
        "cv-bank-is-the-last-step-line",
        P + "evaluation/benchmark/runner.py",
        '_LINES = {"last_step": _cv_line, "noise_bank": _bank_line}',
        '_LINES = {"last_step": _cv_line, "noise_bank": _cv_line}',
        (
            "tests/evaluation/benchmark/test_benchmark_runner.py::test_cv_bank_line_is_the_bank_mean_and_its_spread_is_fitted_around_it",
        ),
        None,
        "cv-bank forecasts the standard line",
    ),
    Mutation(
        "anchored-selection-anchors-at-the-largest-miss",
        P + "learn/fit_model.py",
        '    anchor = min(sc["coverage_miss"] for sc in scores)\n',
        '    anchor = max(sc["coverage_miss"] for sc in scores)\n',
        ("tests/learn/test_fit_model.py::test_anchored_selection_keeps_the_lowest_nll_near_the_smallest_miss",),
        None,
        "the anchored selection measures the tolerance from the largest miss, not the smallest",
    ),
    Mutation(
        "coverage-misses-compared-in-bins",
        P + "learn/fit_model.py",
        '    d = new["coverage_miss"] - old["coverage_miss"]\n',
        '    d = (int(new["coverage_miss"] / width) - int(old["coverage_miss"] / width)) * 2 * width\n',
        ("tests/learn/test_fit_model.py::test_a_coverage_difference_within_the_standard_error_leaves_it_to_the_nll",),
        None,
        "the fit compares the coverage band's misses in fixed bins (the previous rule), not by their difference",
    ),
    Mutation(
        "accel-noise-turns-regardless-of-speed",
        P + "inference/predict.py",
        "kt = torch.stack([kick[t][..., 0] / z[..., 3].clamp(min=ACCEL_NOISE_MIN_SPEED), kick[t][..., 1]], -1)",
        "kt = torch.stack([kick[t][..., 0], kick[t][..., 1]], -1)",
        ("tests/inference/test_predict.py::test_accel_noise_is_a_white_acceleration_kick_of_the_velocity",),
        None,
        "the bank's cross-track kick is a turn rate of its own size, not the kick over the particle's speed",
    ),
    Mutation(
        "bank-noise-of-the-mean-hypothesis",
        P + "inference/human_model.py",
        "accel = (fc.bank_accel_scale * bank.accel_std[j]).to(states.dtype)  # (B, M)",
        "accel = (fc.bank_accel_scale * (bank.log_post.exp() * bank.accel_std).sum(-1, keepdim=True)"
        ".expand(j.shape)).to(states.dtype)  # (B, M)",
        ("tests/inference/test_noise_bank.py::test_bank_process_noise_kicks_each_particle_by_its_hypothesis",),
        None,
        "every particle takes the posterior mean acceleration noise, not that of the hypothesis it was drawn from",
    ),
    Mutation(
        "bank-noise-not-searched",
        P + "learn/fit_model.py",
        '                if key == "bank" and spread["start"] != "noise_bank":  # no effect: recorded as none',
        '                if key == "bank":  # no effect: recorded as none',
        ("tests/learn/test_fit_model.py::test_the_bank_process_noise_is_searched_with_the_banks_start",),
        None,
        "the fit never tries the bank's process noise",
    ),
    Mutation(
        "measured-takes-the-earliest-sample",
        P + "data/smoothing.py",
        'best.scatter_reduce_(0, (b * G + k)[use], l_idx[use], reduce="amax", include_self=True)',
        'best.scatter_reduce_(0, (b * G + k)[use], l_idx[use], reduce="amin", include_self=False)',
        ("tests/data/test_smoothing.py::test_measured_positions_at_the_steps",),
        None,
        "a step's measured position is the earliest sample since the step before, not the latest",
    ),
    Mutation(
        "measured-not-moved-to-the-step",
        P + "data/smoothing.py",
        "    moved = sx + dt[..., None] * gvel\n",
        "    moved = sx + 0.0 * dt[..., None] * gvel\n",
        (
            "tests/data/test_smoothing.py::test_measured_positions_at_the_steps",
            "tests/online/test_predictor.py::test_streaming_equals_batch_on_synthetic_samples",
        ),
        None,
        "an off-step sample is the step's measured position as it is, not moved to the step's time",
    ),
    Mutation(
        "online-bank-window-not-moved",
        P + "online/predictor.py",
        "moved = det[:, 1:] + torch.where((dt.abs() < SAME_TIME)[:, None], torch.zeros_like(vel), dt[:, None] * vel)",
        "moved = det[:, 1:] + torch.zeros_like(vel)",
        (
            "tests/online/test_predictor.py::test_the_bank_window_holds_the_positions_at_the_ticks",
            "tests/online/test_predictor.py::test_streaming_equals_batch_on_synthetic_samples",
        ),
        None,
        "the online bank window keeps an off-tick detection where it was, not moved to the tick",
    ),
    Mutation(
        "measured-takes-samples-released-later",
        P + "data/smoothing.py",
        'obs & gate["accepted_on_arrival"], t0k',
        'obs & ~gate["gated"], t0k',
        ("tests/online/test_predictor.py::test_the_bank_window_is_the_loaders_measured_through_ghosts_and_jumps",),
        None,
        "the measured positions take the samples a later re-start released, which a streaming tracker never had",
    ),
    Mutation(
        "bank-missed-measurement-as-zero",
        P + "inference/noise_bank.py",
        "                upd = go & seen[:, k]\n",
        "                upd = go\n",
        ("tests/inference/test_noise_bank.py::test_missed_measurements_are_predicted_through",),
        None,
        "the bank updates on a missed (NaN) measurement as if the person were at the origin",
    ),
    Mutation(
        "moves-acceptance-reversed",
        P + "inference/moves.py",
        "(torch.log(uniforms[:, s].to(dtype)) < log_pi_p - log_pi)",
        "(torch.log(uniforms[:, s].to(dtype)) < log_pi - log_pi_p)",
        ("tests/inference/test_moves.py",),
        None,
        "the Metropolis-Hastings test accepts by the inverse ratio (moves away from the posterior)",
    ),
    Mutation(
        "moves-prior-support-ignored",
        P + "inference/moves.py",
        "        acc = inside & (torch.log(",
        "        acc = (torch.log(",
        ("tests/inference/test_moves.py::test_moves_sample_the_exact_window_posterior",),
        None,
        "proposals outside the goal prior's disc are accepted",
    ),
    Mutation(
        "moves-conditional-drops-old-evidence",
        P + "inference/moves.py",
        "    post = pre + ll\n",
        "    post = ll\n",
        ("tests/inference/test_moves.py",),
        None,
        "after a move the (beta, gamma) conditional forgets the evidence older than the window",
    ),
    Mutation(
        "moves-window-without-habit",
        P + "inference/moves.py",
        "adv.unsqueeze(-3) + belief.window_log_prior[:, s, None, None, None, :]",
        "adv.unsqueeze(-3)",
        ("tests/inference/test_moves.py::test_window_likelihood_is_the_offline_observation_terms",),
        None,
        "the window's likelihood leaves out the habit prior the filter used",
    ),
    Mutation(
        "moves-window-not-shifted",
        P + "inference/moves.py",
        "        return torch.cat([old[:, 1:], new[:, None]], 1)",
        "        return torch.cat([new[:, None], old[:, 1:]], 1)",
        ("tests/inference/test_moves.py::test_window_likelihood_is_the_offline_observation_terms",),
        None,
        "the newest step overwrites the slot of the oldest-but-one instead of the window shifting",
    ),
    Mutation(
        "bank-settings-not-the-models",
        P + "inference/human_model.py",
        "            bank = noise_bank_posterior(recent_xy.to(states.device), dt, fc.noise_bank)",
        "            bank = noise_bank_posterior(recent_xy.to(states.device), dt, DEFAULT_NOISE_BANK)",
        ("tests/learn/test_fit_model.py::test_checkpoint_round_trip",),
        None,
        "the forecast's noise bank is the module default, not the model's own settings",
    ),
    Mutation(
        "speed-quantile-bins-merged-with-fixed",
        P + "learn/fit_model.py",
        '                key = kind + (" at quantiles" if at_quantiles else "") + (" pooled" if pool else "")',
        '                key = kind + (" pooled" if pool else "")',
        ("tests/learn/test_fit_model.py::test_fit_never_worse_than_its_start",),
        None,
        "step 6 sees only each kind's best habit, not also its best at the quantile speed bins",
    ),
    Mutation(
        "pooled-chain-counted-per-bin",
        P + "learn/habit.py",
        "        if settings.pool_chain:  # one chain over all speeds, its counts in every bin's rows",
        "        if False:  # one chain over all speeds, its counts in every bin's rows",
        ("tests/learn/test_fit_model.py::test_a_pooled_chain_counts_every_bin_together",),
        None,
        "a pooled habit's chain is counted per speed bin after all",
    ),
)


# --------------------------------------------------------------------------------------------
def _tree_files(repo: Path) -> list[str]:
    """The files of the working tree git knows about or would add (tracked, and untracked not ignored)."""
    out = subprocess.run(
        ["git", "-C", str(repo), "ls-files", "-co", "--exclude-standard", "-z"], capture_output=True, check=True
    ).stdout.decode()
    return [f for f in out.split("\0") if f and (repo / f).is_file()]


def _copy_tree(repo: Path, dest: Path) -> None:
    for rel in _tree_files(repo):
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(repo / rel, target)


def _git_state(repo: Path) -> dict:
    def git(*args):
        return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True).stdout.strip()

    return {"commit": git("rev-parse", "HEAD"), "dirty": bool(git("status", "--porcelain"))}


def _run_pytest(work: Path, tests, env: dict, timeout: float, stop_early: bool) -> dict:
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rf", "--tb=no"]
    if stop_early:
        cmd.append("-x")
    cmd += list(tests)
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        tail = exc.stdout or b""
        tail = tail.decode(errors="replace") if isinstance(tail, bytes) else tail
        return {"rc": None, "seconds": time.perf_counter() - t0, "failed": [], "tail": tail[-2000:]}
    out = proc.stdout + proc.stderr
    failed = [ln.split(" ", 1)[1].split(" - ")[0] for ln in out.splitlines() if ln.startswith(("FAILED ", "ERROR "))]
    return {
        "rc": proc.returncode,
        "seconds": time.perf_counter() - t0,
        "failed": failed,
        "tail": "\n".join(out.strip().splitlines()[-15:]),
    }


def _outcome(res: dict) -> str:
    """pytest's exit status as a verdict: 0 survived, 1 caught (tests failed), timeout, or error
    (the tests could not run: collection or import errors also count as caught)."""
    if res["rc"] is None:
        return "timeout"
    return {0: "survived", 1: "caught"}.get(res["rc"], "error")


def _env(work: Path, cache: Path, fused: str, ext_dir: Path | None, threads: int | None) -> dict:
    env = dict(os.environ)
    env.update(PYTHONPATH=str(work), NAVINTENT_CACHE=str(cache), NAVINTENT_FUSED=fused, PYTHONDONTWRITEBYTECODE="1")
    if ext_dir is not None:
        env["TORCH_EXTENSIONS_DIR"] = str(ext_dir)
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    return env


def _check_import(work: Path, env: dict) -> None:
    """The copy's package, not an installed one, must be what the tests import."""
    where = subprocess.run(
        [sys.executable, "-c", "import navintent_torch; print(navintent_torch.__file__)"],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    if not Path(where).resolve().is_relative_to(work.resolve()):
        raise SystemExit(f"the tests would import {where}, not the copy in {work}: check PYTHONPATH")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default="", help="comma-separated mutation names (default: all)")
    ap.add_argument("--issue", action="store_true", help="only the five mutations of issue 17")
    ap.add_argument(
        "--fused",
        choices=["1", "0", "both"],
        default="1",
        help="NAVINTENT_FUSED for the test runs (both: each mutation twice)",
    )
    ap.add_argument("--repo", default=str(REPO), help="the checkout to mutate (default: this one)")
    ap.add_argument("--timeout", type=float, default=1200.0, help="seconds per test run")
    ap.add_argument("--threads", type=int, default=None, help="OMP_NUM_THREADS of the test runs")
    ap.add_argument("--no-baseline", action="store_true", help="skip the unmutated runs")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("--list", action="store_true", help="list the mutations and exit")
    args = ap.parse_args(argv)

    muts = list(MUTATIONS)
    if args.issue:
        muts = [m for m in muts if m.issue is not None]
    if args.only:
        names = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = sorted(set(names) - {m.name for m in MUTATIONS})
        if unknown:
            ap.error(f"unknown mutation(s) {unknown}; --list shows them")
        muts = [m for m in muts if m.name in names]
    if args.list:
        for m in MUTATIONS:
            print(f"{m.name:40s} {'issue ' + str(m.issue) if m.issue else '':8s} {m.file}: {m.note}")
        return 0
    if not muts:
        ap.error("no mutation selected")
    out = Path(args.out) if args.out else None
    if out is not None:  # check the output path before the long work
        out.parent.mkdir(parents=True, exist_ok=True)
        if not os.access(out.parent, os.W_OK):
            ap.error(f"cannot write {out}")
    repo = Path(args.repo).resolve()
    modes = ["1", "0"] if args.fused == "both" else [args.fused]

    results = []
    with tempfile.TemporaryDirectory(prefix="navintent-mutations-") as tmp:
        tmp = Path(tmp)
        work = tmp / "project"
        _copy_tree(repo, work)
        shared = repo.parent / "shared"
        if shared.exists():
            (tmp / "shared").symlink_to(shared, target_is_directory=True)
        cache = tmp / "cache"
        cache.mkdir()
        for f in (repo / "checkpoints").glob("ttr-*.pt"):  # seed the table cache (the small table)
            shutil.copy2(f, cache / f.name)
        _check_import(work, _env(work, cache, modes[0], None, args.threads))

        baseline = {}
        if not args.no_baseline:
            sets = sorted({(mode, m.tests) for m in muts for mode in modes if mode == "1" or not m.kernel})
            for mode, tests in tqdm(sets, desc="baseline (unmutated)", unit="run", file=sys.stderr):
                res = _run_pytest(work, tests, _env(work, cache, mode, None, args.threads), args.timeout, True)
                baseline[(mode, tests)] = res
                if _outcome(res) != "survived":
                    print(
                        json.dumps(
                            {"error": "the unmutated tests do not pass", "fused": mode, "tests": tests, "result": res},
                            indent=2,
                        )
                    )
                    return 1
        runs = [(m, mode) for m in muts for mode in modes if mode == "1" or not m.kernel]
        bar = tqdm(runs, desc="mutations", unit="run", file=sys.stderr)
        for m, mode in bar:
            bar.set_postfix_str(f"{m.name} (fused={mode})")
            path = work / m.file
            original = path.read_text()
            entry = {
                "name": m.name,
                "file": m.file,
                "issue": m.issue,
                "note": m.note,
                "tests": list(m.tests),
                "fused": mode,
            }
            count = original.count(m.old)
            if count != 1:
                entry.update(outcome="not applicable", detail=f"the text to replace occurs {count} times")
                results.append(entry)
                continue
            ext = tmp / f"ext-{m.name}" if m.kernel else None
            try:
                path.write_text(original.replace(m.old, m.new))
                res = _run_pytest(
                    work, m.tests, _env(work, cache, mode, ext, args.threads), args.timeout, stop_early=m.issue is None
                )
            finally:
                path.write_text(original)
                if ext is not None:
                    shutil.rmtree(ext, ignore_errors=True)
            entry.update(outcome=_outcome(res), seconds=round(res["seconds"], 1), failed=res["failed"])
            if entry["outcome"] != "caught":
                entry["tail"] = res["tail"]
            results.append(entry)

    def summary(rows):
        rows = [r for r in rows if r["outcome"] != "not applicable"]
        caught = sum(r["outcome"] in ("caught", "error", "timeout") for r in rows)
        return {"caught": caught, "total": len(rows), "rate": (caught / len(rows)) if rows else None}

    report = {
        "command": " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:])),
        "repo": str(repo),
        **_git_state(repo),
        "python": sys.version.split()[0],
        "summary": {
            "overall": summary(results),
            **{f"fused={mode}": summary([r for r in results if r["fused"] == mode]) for mode in modes},
            "issue": summary([r for r in results if r["issue"] is not None]),
        },
        "survivors": sorted({r["name"] for r in results if r["outcome"] == "survived"}),
        "not_applicable": sorted({r["name"] for r in results if r["outcome"] == "not applicable"}),
        "baseline": [
            {"fused": mode, "tests": list(tests), "seconds": round(r["seconds"], 1)}
            for (mode, tests), r in baseline.items()
        ],
        "mutations": results,
    }
    text = json.dumps(report, indent=2)
    print(text)
    if out is not None:
        out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
