"""The posterior check run (``navintent posterior-check``): the filter against the exact posterior,
simulation-based calibration, posterior predictive checks on SFU-Store-Nav, plots and ``report.json``.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from ..model.habit import HabitConfig, HabitPrior
from ..utils.paths import default_data_dir
from .calibration import SBCResult, simulation_based_calibration
from .exact import agreement_check, direct_log_posterior, joint_marginals
from .model import area_goal_grid, make_goal_grid, make_problem, track_windows
from .predictive import online_vs_offline, posterior_predictive_check

__all__ = ["PosteriorCheckConfig", "posterior_check_command", "default_data_path"]


# -- plots ---------------------------------------------------------------------------------
def _plot_sbc(res: SBCResult, path):
    from ..utils.plotting import make_figure, save_figure

    names = list(res.ranks)
    fig, axes = make_figure(1, len(names) + 1, figsize=(2.6 * (len(names) + 1), 2.8))
    n = res.hpd.numel()
    for ax, q in zip(axes[:-1], names):
        r = res.ranks[q].cpu().numpy()
        ax.hist(r, bins=res.n_bins, range=(-0.5, res.num_draws + 0.5), color="tab:blue", alpha=0.8)
        ax.axhline(n / res.n_bins, color="k", lw=1, ls="--")
        ax.set_title(f"{q}\nchi2 p={res.rank_pvalues[q]:.2g}", fontsize=9)
        ax.set_xlabel("rank")
    ax = axes[-1]
    ax.hist(res.hpd.cpu().numpy(), bins=res.n_bins, range=(0, 1), color="tab:orange", alpha=0.8)
    ax.axhline(n / res.n_bins, color="k", lw=1, ls="--")
    ax.set_title(f"joint HPD statistic\ncov50={res.coverage50:.2f} cov90={res.coverage90:.2f}", fontsize=9)
    ax.set_xlabel("posterior mass above truth")
    return save_figure(fig, path)


def _plot_ppc(ppc: dict, path):
    from ..utils.plotting import make_figure, save_figure

    s = ppc["samples"]
    fig, axes = make_figure(1, 4, figsize=(16, 3.4))
    import numpy as np

    def grid_edges(nodes):  # one bin per control value, edges half-way between them
        nodes = np.asarray(nodes, dtype=float)
        mid = 0.5 * (nodes[1:] + nodes[:-1])
        return np.r_[nodes[0] - (mid[0] - nodes[0]), mid, nodes[-1] + (nodes[-1] - mid[-1])]

    specs = (
        ("speed", "speed (m/s)", np.linspace(0.0, 2.2, 23)),
        ("turn_rate", "turn rate (rad/s)", grid_edges(ppc["omegas"])),
        ("accel", "acceleration (m/s^2)", grid_edges(ppc["accels"])),
    )
    for ax, (key, label, edges) in zip(axes[:3], specs):
        for name, col in (("observed", "k"), ("posterior", "tab:blue"), ("prior", "tab:gray")):
            ax.hist(
                s[name][key].cpu().numpy(), bins=edges, density=True, histtype="step", color=col, lw=1.5, label=name
            )
        ax.set_xlabel(label)
        ax.set_title(f"W1 post {ppc['posterior'][key + '_w1']:.3f}, prior {ppc['prior'][key + '_w1']:.3f}", fontsize=9)
    ax = axes[3]
    for name, col in (("observed", "k"), ("posterior", "tab:blue"), ("prior", "tab:gray")):
        hst = s[name]["control_hist"]
        ax.step(range(hst.numel()), (hst / hst.sum()).numpy(), where="mid", color=col, label=name)
    ax.set_xlabel("control index (omega-major)")
    ax.set_title(f"TV post {ppc['posterior']['control_tv']:.3f}, prior {ppc['prior']['control_tv']:.3f}", fontsize=9)
    axes[0].legend(fontsize=8)
    return save_figure(fig, path)


def _plot_online(ovo: dict, path):
    from ..utils.plotting import make_figure, save_figure

    fig, axes = make_figure(1, 3, figsize=(12, 3.2))
    t = ovo["times"].numpy()
    for ax, key, label in zip(
        axes,
        ("beta_tv", "gamma_tv", "goal_distance_m"),
        ("TV of beta marginal", "TV of gamma marginal", "mean-goal distance (m)"),
    ):
        x = ovo[key].detach().cpu().double()
        for row in x:
            ax.plot(t, row.numpy(), color="tab:gray", lw=0.5, alpha=0.5)
        ax.plot(t, x.mean(0).numpy(), color="tab:red", lw=2, label="mean over windows")
        ax.set_xlabel("time in window (s)")
        ax.set_ylabel(label)
    axes[0].legend(fontsize=8)
    return save_figure(fig, path)


# -- the command ---------------------------------------------------------------------------
REPORT_FILES = ("report.json", "*.png")
"""What :func:`posterior_check_command` writes into its output folder."""


def agreement_habit(controls: torch.Tensor, keep: float = 20.0) -> HabitPrior:
    """A fixed Markov habit prior for the agreement checks: ``p0(u | c) ∝ 1 + keep [u = c]`` (and
    uniform without a previous control), in the dtype of ``controls (U, 2)``."""
    U = controls.shape[0]
    settings = HabitConfig("markov", pseudo_count=1.0)
    counts = torch.zeros(1, U + 1, U, dtype=torch.float64)
    counts[0, torch.arange(U), torch.arange(U)] = keep
    return HabitPrior.from_counts(counts, controls.double(), settings).to(controls.dtype)


def default_data_path() -> Path:
    """``<repo>/../shared/data/sfu_store_nav``, where the project keeps the real data."""
    return default_data_dir() / "sfu_store_nav"


@dataclass(frozen=True)
class PosteriorCheckConfig:
    """Sizes of :func:`posterior_check_command` (defaults: a few minutes on 2 CPU cores).

    Attributes:
        n_sbc: SBC simulations.
        sbc_steps: controls per SBC trajectory.
        sbc_draws: posterior draws per SBC simulation (``+1`` a multiple of ``sbc_bins``).
        sbc_bins: bins of the rank chi-square tests.
        goal_axis: SBC goal grid positions (m) on x and on y.
        goal_headings: SBC goal grid headings (rad).
        n_agree: synthetic trajectories of the agreement check.
        agree_t_max: their longest duration (s).
        window: steps per real-data window; min_mean_speed: m/s, windows kept;
        max_windows: at most this many windows (``None``: all).
        grid_step, grid_margin, grid_headings: the real-data goal grid (m, m, count).
        ppc_draws: simulated trajectories per window and predictive.
        betas, gammas: the hypothesis grids (the filter's defaults).
    """

    n_sbc: int = 500
    sbc_steps: int = 15
    sbc_draws: int = 99
    sbc_bins: int = 10
    goal_axis: tuple[float, ...] = (1.5, 4.0, 6.5)
    goal_headings: tuple[float, ...] = (-2.0 * math.pi / 3, 0.0, 2.0 * math.pi / 3)
    n_agree: int = 64
    agree_t_max: float = 6.0
    window: int = 40
    min_mean_speed: float = 0.3
    max_windows: int | None = None
    grid_step: float = 1.0
    grid_margin: float = 1.0
    grid_headings: int = 4
    ppc_draws: int = 50
    betas: tuple[float, ...] = (0.1, 10.0)
    gammas: tuple[float, ...] = (0.9, 0.99)

    def __post_init__(self):
        from ..utils.validation import check_int

        for name, flag, lo in (
            ("n_sbc", "--sbc-sims", 1),
            ("sbc_steps", "--sbc-steps", 1),
            ("sbc_draws", "--sbc-draws", 1),
            ("sbc_bins", "--sbc-bins", 2),
            ("n_agree", "n_agree", 1),
            ("window", "--window", 2),
            ("ppc_draws", "--ppc-draws", 1),
            ("grid_headings", "grid_headings", 1),
        ):
            check_int(getattr(self, name), flag, lo)
        check_int(self.max_windows, "--max-windows", 1, allow_none=True)
        if (self.sbc_draws + 1) % self.sbc_bins:
            raise ValueError(
                f"--sbc-draws + 1 ({self.sbc_draws + 1}) must be a multiple of --sbc-bins ({self.sbc_bins})"
            )
        for name in ("agree_t_max", "grid_step", "grid_margin", "min_mean_speed"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float))
                or not math.isfinite(v)
                or v < 0
                or (v == 0 and name in ("agree_t_max", "grid_step"))
            ):
                raise ValueError(
                    f"{name} must be a finite number > 0 (>= 0 for grid_margin, min_mean_speed), got {v!r}"
                )


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().tolist()
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


def posterior_check_command(
    out_dir,
    data=None,
    n_sbc: int | None = None,
    seed: int = 0,
    table=None,
    progress: bool = True,
    settings: PosteriorCheckConfig | None = None,
    force: bool = False,
) -> dict:
    """Run all offline posterior checks and write ``out_dir/report.json`` and the plots.

    1. Agreement: the static-grid filter against the exact Pyro posterior on
       synthetic trajectories (variable lengths, control indices) and, when
       the data is there, on real windows (continuous controls).
    2. Simulation-based calibration (:func:`simulation_based_calibration`).
    3. Real data (SFU-Store-Nav windows): posterior predictive check and
       online-versus-offline distances.

    Everything runs in float64 on the CPU.

    Args:
        out_dir: output folder (created).
        data: SFU-Store-Nav folder or file; ``None`` = :func:`default_data_path`;
            ``False`` skips the real-data parts. Where the default path is missing
            the report says so (the synthetic parts still run); a path given that
            does not exist is an error.
        n_sbc: SBC simulations (overrides ``settings.n_sbc``).
        seed: seeds everything.
        table: the :class:`~navintent_torch.model.ttr.TTRTable`; default the cached ``default`` table.
        progress: progress bars.
        settings: :class:`PosteriorCheckConfig` (default sizes).
        force: allow overwriting files tracked by git in ``out_dir``.

    Raises:
        FileNotFoundError: ``data`` given and missing.
        ValueError: an output folder that cannot be written, bad settings.

    Returns:
        The report (also written as JSON): ``filter_vs_exact_tv_max``,
        ``sbc_pvalues`` (chi-square rank p-values per quantity),
        ``sbc_pit_pvalues``, ``coverage50``, ``coverage90``, ``ppc_distances``,
        ``prior_predictive_distances``, ``online_vs_offline``, ``real_data``
        (``"ok"`` or why absent), details, timings and the plot paths.
    """
    from ..data.synthetic import make_dataset
    from ..model.policy import BoltzmannPolicy
    from ..model.ttr import load_or_build
    from ..model.value import QFunction
    from ..utils.outputs import check_output_dir, write_text_atomic
    from ..utils.validation import check_seed

    s = settings or PosteriorCheckConfig()
    if n_sbc is not None:
        s = PosteriorCheckConfig(**{**asdict(s), "n_sbc": n_sbc})
    check_seed(seed, "--seed")
    if data is not None and data is not False and not Path(data).exists():
        raise FileNotFoundError(
            f"--data {data} does not exist (leave it out for the default {default_data_path()}, or pass --no-data)"
        )
    out_dir = check_output_dir(out_dir, force=force, what="--out folder", writes=REPORT_FILES)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    timings = {}
    if table is None:
        table = load_or_build(progress=progress)
    policy = BoltzmannPolicy(QFunction(copy.deepcopy(table).double()))
    report = {"table_key": table.settings.key(), "seed": int(seed), "settings": asdict(s)}
    plots = {}

    # 1. agreement on synthetic data (variable lengths: the usual arrival rule)
    tt = time.perf_counter()
    syn = make_dataset(
        s.n_agree, seed, beta_choices=s.betas, gamma_choices=s.gammas, policy=policy, t_max=s.agree_t_max
    )
    grid = make_goal_grid(s.goal_axis, s.goal_axis, s.goal_headings)
    agree = agreement_check(policy, syn.states, syn.control_indices, syn.state_mask, grid, s.betas, s.gammas)
    report["agreement_synthetic"] = {
        "trajectories": len(syn),
        "goals": grid.shape[0],
        "tv_max": agree["tv_max"],
        "tv_direct_max": agree["tv_direct_max"],
        "pyro_vs_direct_logp_max": agree["pyro_vs_direct_max"],
    }
    tv_max = agree["tv_max"]
    # the same with a habit prior on (a Markov prior that favours keeping the previous control)
    hpol = BoltzmannPolicy(policy.q, habit=agreement_habit(policy.controls))
    syn_h = make_dataset(
        s.n_agree, seed + 1, beta_choices=s.betas, gamma_choices=s.gammas, policy=hpol, t_max=s.agree_t_max
    )
    agree_h = agreement_check(hpol, syn_h.states, syn_h.control_indices, syn_h.state_mask, grid, s.betas, s.gammas)
    report["agreement_synthetic_habit"] = {
        "trajectories": len(syn_h),
        "tv_max": agree_h["tv_max"],
        "tv_direct_max": agree_h["tv_direct_max"],
    }
    tv_max = max(tv_max, agree_h["tv_max"])
    timings["agreement_synthetic"] = time.perf_counter() - tt

    # 2. SBC
    tt = time.perf_counter()
    sbc = simulation_based_calibration(
        policy,
        grid,
        n_sims=s.n_sbc,
        n_steps=s.sbc_steps,
        betas=s.betas,
        gammas=s.gammas,
        num_draws=s.sbc_draws,
        n_bins=s.sbc_bins,
        seed=seed,
        progress=progress,
    )
    report["sbc"] = sbc.summary()
    report["sbc_pvalues"] = sbc.rank_pvalues
    report["sbc_pit_pvalues"] = sbc.pit_pvalues
    report["coverage50"] = sbc.coverage50
    report["coverage90"] = sbc.coverage90
    plots["sbc"] = str(_plot_sbc(sbc, out_dir / "sbc_ranks.png"))
    timings["sbc"] = time.perf_counter() - tt

    # 3. real data
    report["ppc_distances"] = None
    report["prior_predictive_distances"] = None
    report["online_vs_offline"] = None
    if data is False:
        report["real_data"] = "skipped (data=False)"
    else:
        path = Path(data) if data is not None else default_data_path()
        if not path.exists():
            report["real_data"] = f"absent: no SFU-Store-Nav data at {path}"
        else:
            from ..data import load_sfu_store_nav

            tt = time.perf_counter()
            res = load_sfu_store_nav(path)
            states, controls, info = track_windows(res.tracks, s.window, s.min_mean_speed, s.max_windows)
            states, controls = states.double(), controls.double()
            rgrid = area_goal_grid(
                torch.cat([t.states[:, :2] for t in res.tracks]).double(), s.grid_margin, s.grid_step, s.grid_headings
            )
            agree_r = agreement_check(policy, states, controls, None, rgrid, s.betas, s.gammas)
            agree_rh = agreement_check(hpol, states, controls, None, rgrid, s.betas, s.gammas)
            tv_max = max(tv_max, agree_r["tv_max"], agree_rh["tv_max"])
            prob = make_problem(policy, states, controls, None, rgrid, s.betas, s.gammas, progress=progress)
            ppc = posterior_predictive_check(prob, s.ppc_draws, seed)
            ovo = online_vs_offline(prob, seed=seed)
            marg = joint_marginals(direct_log_posterior(prob))
            report["real_data"] = "ok"
            report["real_data_info"] = {
                "path": str(path),
                "windows_total": info["total"],
                "windows_used": info["kept"],
                "window_steps": s.window,
                "goals": rgrid.shape[0],
                "agreement_tv_max": agree_r["tv_max"],
                "agreement_habit_tv_max": agree_rh["tv_max"],
                "posterior_beta10_mean": float(marg["beta"][:, -1].mean()),
                "posterior_gamma099_mean": float(marg["gamma"][:, -1].mean()),
            }
            report["ppc_distances"] = ppc["posterior"]
            report["prior_predictive_distances"] = ppc["prior"]
            report["online_vs_offline"] = ovo["summary"]
            plots["ppc"] = str(_plot_ppc(ppc, out_dir / "ppc_histograms.png"))
            plots["online_vs_offline"] = str(_plot_online(ovo, out_dir / "online_vs_offline.png"))
            timings["real_data"] = time.perf_counter() - tt
    report["filter_vs_exact_tv_max"] = tv_max
    report["plots"] = plots
    timings["total"] = time.perf_counter() - t0
    report["seconds"] = {k: round(v, 2) for k, v in timings.items()}
    report = _jsonable(report)
    write_text_atomic(out_dir / "report.json", json.dumps(report, indent=2))
    return report
