"""The body of ``navintent benchmark``: the standard ETH/UCY benchmark, from the scenes to the report.

:func:`run_benchmark` plans the scenes, cuts the windows from the raw annotations, fits what each
scene needs on the *other* scenes (the CV spread; the human model with ``--model fit``), scores
every window (in this process or sharded over Dask), aggregates and writes ``benchmark.json``,
``benchmark.md`` and the figures. The pieces are in :mod:`navintent_torch.evaluation.benchmark`
(protocol, runner, sharding, report) and :mod:`navintent_torch.evaluation.sample_metrics`.

The human model of ``pf`` (``--model``):

* ``thesis``: :meth:`HumanModel.thesis(table, h=0.4) <navintent_torch.inference.human_model.HumanModel.thesis>`,
  the same for every scene (nothing fitted).
* ``fit`` (the default): a model fitted for each scene on the *other* scenes' files (leave one scene
  out) by :func:`navintent_torch.learn.fit_model.fit_human_model`, the ``train/`` splits to fit and
  the ``val/`` splits to validate, from their causal and smoothed loads
  (:func:`~navintent_torch.data.load_paired`).
* a file: :func:`navintent_torch.learn.fit_model.load_human_model`.

Where :mod:`navintent_torch.learn.fit_model` is missing, :func:`check_model_spec` fails at once with
a message saying so (nothing is faked). The scores of a window do not depend on the executor, the
number of workers or the chunk size (see :mod:`navintent_torch.evaluation.benchmark.runner`).
"""

from __future__ import annotations

import importlib
import math
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from ..data.tracks import DataError
from ..evaluation.benchmark.protocol import BenchmarkProtocol, make_windows, plan_scenes
from ..evaluation.benchmark.runner import (
    METHODS,
    PF_VARIANTS,
    BenchmarkConfig,
    SceneContext,
    fit_cv_spread,
    is_pf,
    merge_chunks,
    score_chunk,
    settings_dict,
)
from ..evaluation.benchmark.sharding import DaskExecutor, InProcessExecutor, require_dask

__all__ = [
    "run_benchmark",
    "benchmark_habit_data",
    "benchmark_fit_windows",
    "PLACES",
    "place_of",
    "QUICK_SETTINGS",
    "QUICK_MAX_WINDOWS",
    "POINT_FORECAST",
    "aggregate",
    "check_output",
    "MODEL_SPECS",
    "ModelUnavailable",
    "check_model_spec",
    "scene_model",
    "model_is_per_scene",
]

MODEL_SPECS = ("fit", "thesis")
"""The named model choices; anything else is a path to a saved model."""


class ModelUnavailable(RuntimeError):
    """The chosen ``--model`` cannot be made in this installation (the message says why)."""


def _fit_module(what: str):
    try:
        mod = importlib.import_module("navintent_torch.learn.fit_model")
    except ImportError as exc:
        raise ModelUnavailable(
            f"--model {what} needs navintent_torch.learn.fit_model (fit_human_model, "
            f"load_human_model), which this installation does not have ({exc}); "
            f"use --model thesis"
        ) from exc
    return mod


def check_model_spec(spec: str) -> str:
    """Check, before any long work, that ``spec`` can be honoured; returns it normalised.

    Raises:
        ModelUnavailable: ``fit`` or a file without :mod:`navintent_torch.learn.fit_model`, or
            a file that does not exist.
    """
    spec = str(spec).strip()
    if spec in MODEL_SPECS:
        if spec == "fit" and not hasattr(_fit_module("fit"), "fit_human_model"):
            raise ModelUnavailable(
                "--model fit needs navintent_torch.learn.fit_model.fit_human_model, which "
                "this installation's fit_model module does not define; use --model thesis"
            )
        return spec
    path = Path(spec)
    if not path.is_file():
        raise ModelUnavailable(f"--model {spec}: not 'fit', 'thesis' or an existing model file")
    if not hasattr(_fit_module(spec), "load_human_model"):
        raise ModelUnavailable(
            f"--model {spec} needs navintent_torch.learn.fit_model.load_human_model, which this "
            f"installation's fit_model module does not define"
        )
    return spec


def model_is_per_scene(spec: str) -> bool:
    """Whether ``spec`` gives a different model for every scene (``fit``)."""
    return spec == "fit"


PLACES: dict[str, tuple[str, ...]] = {
    "eth": ("biwi_eth",),
    "hotel": ("biwi_hotel",),
    "univ": ("students001", "students003", "uni_examples"),
    "zara": ("crowds_zara01", "crowds_zara02", "crowds_zara03"),
}
"""The recording places of the ETH/UCY files (stems; a file ``<stem>_train.txt`` / ``<stem>_val.txt``
is of its stem's place): what ``balance=True`` draws evenly from."""


def place_of(file_name: str) -> str:
    """The place (:data:`PLACES`) of an ETH/UCY file name; its own stem for a file of no known place."""
    stem = Path(file_name).stem
    for suffix in ("_train", "_val"):
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
    return next((place for place, stems in PLACES.items() if stem in stems), stem)


def _even_quotas(sizes: list[int], total: int) -> list[int]:
    """How many of each group to take for at most ``total`` in all, as evenly as the sizes allow
    (a group smaller than its share gives the rest to the others)."""
    quota, left = [0] * len(sizes), total
    order = sorted(range(len(sizes)), key=lambda i: sizes[i])
    for k, i in enumerate(order):
        quota[i] = min(sizes[i], left // (len(sizes) - k))
        left -= quota[i]
    return quota


def _place_subsample(groups: list[str], n_max: int, seed: int, balance: bool) -> torch.Tensor:
    """Sorted indices of at most ``n_max`` items with group labels ``groups``: a seeded uniform
    subsample, or (``balance``) as even a share of each group as its size allows."""
    n = len(groups)
    g = torch.Generator().manual_seed(int(seed))
    if n <= n_max and not balance:
        return torch.arange(n)
    if not balance:
        return torch.randperm(n, generator=g)[:n_max].sort().values
    labels = sorted(set(groups))
    members = [[i for i, x in enumerate(groups) if x == lab] for lab in labels]  # set-up only
    quota = _even_quotas([len(m) for m in members], min(n_max, n))
    keep = []
    for m, q in zip(members, quota):
        perm = torch.randperm(len(m), generator=g)[:q]
        keep += [m[int(i)] for i in perm]
    return torch.tensor(sorted(keep), dtype=torch.int64)


def benchmark_fit_windows(
    files, max_windows: int, seed: int, protocol: BenchmarkProtocol = BenchmarkProtocol(), balance: bool = False
):
    """The :class:`~navintent_torch.evaluation.benchmark.protocol.Windows` that
    :func:`benchmark_fit_data` makes its pieces of: every window of the protocol in ``files`` (m,
    ``(C, window_len, 2)``), a seeded subsample of at most ``max_windows`` (with ``balance``, as even
    a share of each place's windows as their numbers allow). Raises ``ValueError`` where ``files``
    hold no window."""
    w = make_windows(files, "fit", protocol, seed)
    if len(w) == 0:
        raise ValueError(f"no window of the protocol in {[p.name for p in files]}")
    if len(w) > max_windows or balance:
        file_places = [place_of(f) for f in w.files]
        places = [file_places[i] for i in w.file_index.tolist()]
        w = w.index(_place_subsample(places, max_windows, seed, balance))
    return w


def benchmark_fit_data(
    files, max_windows: int, seed: int, protocol: BenchmarkProtocol = BenchmarkProtocol(), balance: bool = False
):
    """:class:`~navintent_torch.learn.fit_model.FitData` of training files cut and estimated exactly as
    the scored windows are: every window of the protocol (a seeded subsample of at most
    ``max_windows``; with ``balance``, as even a share of each place's windows as their numbers
    allow, :data:`PLACES`, instead of a share in proportion to them), the front end over its
    observed positions only, the raw future positions as the truth (``n_obs`` observed states)."""
    from ..evaluation.benchmark.runner import observe_windows
    from ..learn.fit_model import FitData

    w = benchmark_fit_windows(files, max_windows, seed, protocol, balance)
    n_obs, L = protocol.n_obs, protocol.window_len
    states, controls, hstd = observe_windows(w.observed, protocol)
    C = len(w)
    full = torch.zeros(C, L, 4, dtype=torch.float64)
    full[:, :n_obs] = states
    ctrl = torch.zeros(C, L - 1, 2, dtype=torch.float64)
    ctrl[:, : n_obs - 1] = controls
    truth = torch.zeros(C, L, 4, dtype=torch.float64)
    truth[..., :2] = w.xy
    truth[:, :n_obs] = states
    std = torch.zeros(C, L, 4, dtype=torch.float64)
    settings = BenchmarkConfig()
    std[..., 0] = settings.position_std
    std[..., 1] = settings.position_std
    std[..., 3] = settings.speed_std
    std[:, :n_obs, 2] = hstd
    std[:, n_obs:, 2] = hstd[:, -1:]
    measured = w.xy.clone().double()
    measured[:, n_obs:] = math.nan  # the future is never a measurement the model sees
    return FitData(
        full.float(),
        ctrl.float(),
        truth.float(),
        torch.ones(C, L, dtype=torch.bool),
        std.float(),
        w.names(),
        n_obs=n_obs,
        measured=measured.float(),
    )


def benchmark_habit_data(files, max_tracks: int, seed: int, balance: bool = False):
    """:class:`~navintent_torch.learn.fit_model.FitData` of the smoothed whole tracks of training files
    (the loader's ``causal=False`` estimate): what the habit prior is fitted on (see
    :func:`~navintent_torch.learn.fit_model.fit_human_model`'s ``habit_fit``); at most
    ``max_tracks`` (with ``balance``, as even a share of each place's tracks as they allow)."""
    from ..data import load_dataset
    from ..learn.fit_model import fit_data

    tracks, places = [], []
    for path in files:
        got = load_dataset("eth-ucy", str(path), causal=False).tracks
        tracks.extend(got)
        places += [place_of(Path(path).name)] * len(got)
    if not tracks:
        raise ValueError(f"no track in {[p.name for p in files]}")
    if balance:
        keep = _place_subsample(places, max_tracks, seed, True).tolist()
        tracks = [tracks[i] for i in keep]
    return fit_data(tracks, tracks, None, max_tracks, seed)


def scene_model(
    spec: str,
    plan=None,
    table=None,
    h: float = 0.4,
    seed: int = 0,
    progress: bool = True,
    fit_windows: int = 800,
    fit_overrides: dict | None = None,
    balance: bool = False,
):
    """The :class:`~navintent_torch.inference.human_model.HumanModel` for one scene.

    Args:
        spec: ``"thesis"``, ``"fit"`` or a path (see :func:`check_model_spec`).
        plan: the scene's :class:`~.protocol.ScenePlan` (its ``train_files`` are what ``fit`` fits on).
        table: the TTR table (default: :func:`~navintent_torch.model.ttr.load_or_build`'s).
        h: the model's step (s).
        seed: the fit's seed.
        progress: show the fit's progress.
        fit_windows: with ``fit``: at most this many fitting and validation windows.
        fit_overrides: with ``fit``: :class:`~navintent_torch.learn.fit_model.FitModelConfig` fields
            (a smaller search, say).
        balance: with ``fit``: draw the fitting, validation and habit data evenly from the training
            places (:data:`PLACES`) instead of in proportion to their windows (tracks).

    Returns:
        The model (its ``info`` records what it was fitted on).
    """
    spec = check_model_spec(spec)
    if spec == "thesis":
        from ..inference.human_model import HumanModel
        from ..model.ttr import load_or_build

        return HumanModel.thesis(load_or_build(progress=progress) if table is None else table, h=h)
    mod = _fit_module(spec)
    if spec == "fit":
        if plan is None:
            raise ValueError("--model fit needs the scene's plan (its training files)")
        train = [p for p in plan.train_files if p.parent.name == "train"]
        val = [p for p in plan.train_files if p.parent.name == "val"]
        if not val:
            raise ValueError(f"--model fit for {plan.scene}: no val/ files of the other scenes to validate on")
        cfg = mod.FitModelConfig(
            **{**dict(episode=20, observed=8, seed=seed, max_pieces=fit_windows), **(fit_overrides or {})}
        )
        fit_d = benchmark_fit_data(train, cfg.max_pieces, seed, balance=balance)
        val_d = benchmark_fit_data(val, cfg.max_pieces, seed + 1, balance=balance)
        hab_f = benchmark_habit_data(train, 10 * cfg.max_pieces, seed, balance=balance)
        hab_v = benchmark_habit_data(val, 10 * cfg.max_pieces, seed + 1, balance=balance)
        model = mod.fit_human_model(
            [],
            table=table,
            config=cfg,
            progress=progress,
            fit=fit_d,
            val=val_d,
            h=h,
            log=print if progress else None,
            habit_fit=hab_f,
            habit_val=hab_v,
        )
        info = dict(getattr(model, "info", {}) or {})
        info.setdefault(
            "benchmark_fit",
            {
                "scene_held_out": plan.scene,
                "train_files": [f"train/{p.name}" for p in train],
                "val_files": [f"val/{p.name}" for p in val],
                "balanced_by_place": bool(balance),
            },
        )
        model.info = info
    else:
        model = mod.load_human_model(spec, table=table)
    if abs(float(model.h) - h) > 1e-9:
        raise ModelUnavailable(f"--model {spec}: the model's step is {model.h} s, the benchmark's is {h} s")
    return model


QUICK_SETTINGS = BenchmarkConfig(n_samples=300, best_of=20, coverage_draws=64, chunk_size=64)
"""``--quick``: fewer samples (a development run, not the benchmark)."""

QUICK_MAX_WINDOWS = 60
"""``--quick``: windows per scene (evenly spread)."""

POINT_FORECAST = {
    "cv": "the constant-velocity line (velocity from the last two observed positions)",
    "cv-bank": "the constant-velocity line from the noise bank's position and velocity over the observed "
    "positions (navintent_torch.inference.noise_bank)",
    "pf": "the mean of the particles at each step, or their geometric median where the model's "
    "forecast.point is 'median' (recorded per scene under scenes.<scene>.model.forecast)",
}


def _spread_record(cv) -> dict | None:
    """A fitted CV spread's per-horizon standard deviations (m) for ``benchmark.json``."""
    if cv is None:
        return None
    return {
        "horizons_s": list(cv.horizons_s),
        "std_along": [math.sqrt(v) for v in cv.var_par],
        "std_across": [math.sqrt(v) for v in cv.var_perp],
    }


def check_output(out, overwrite: bool) -> Path:
    """The output folder; refuses to overwrite an earlier ``benchmark.json`` unless ``overwrite``."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} exists and is not a folder")
    if (out / "benchmark.json").exists() and not overwrite:
        raise FileExistsError(f"{out / 'benchmark.json'} exists; pass --overwrite or choose another --out")
    return out


def _subsample(n: int, k: int | None) -> torch.Tensor | None:
    if k is None or k >= n:
        return None
    return torch.unique(torch.linspace(0, n - 1, k).round().long())


def _machine() -> dict:
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "load_average_at_start": None if load is None else [round(x, 2) for x in load],
    }


def _finite_mean(x):
    ok = np.isfinite(x)
    return float(x[ok].mean()) if ok.any() else None


def aggregate(merged: dict, best_of: int) -> dict:
    """Per-method means of the per-window scores (``kde_nll`` and ``nll_final`` over the windows with
    a finite value)."""
    out = {}
    for m, s in merged.items():
        out[m] = {
            "ade": float(s["ade"].mean()),
            "fde": float(s["fde"].mean()),
            f"ade_best{best_of}": float(s["ade_best"].mean()),
            f"fde_best{best_of}": float(s["fde_best"].mean()),
            "kde_nll": _finite_mean(s["kde_nll"]),
            "nll_final": _finite_mean(s["nll_final"]),
            "coverage90": float(s["coverage90"].mean()),
            "kde_singular": int(s["kde_singular"].sum()),
            "step_error": [float(x) for x in s["step_err"].mean(0)],
        }
    return out


def _variants(methods, model, table, h: float, progress: bool) -> dict:
    """The models of the ``pf-`` variants among ``methods``: the thesis's, and ``model`` with one
    part switched off (:func:`~navintent_torch.learn.fit_model.ablations`)."""
    wanted = [m for m in methods if m in PF_VARIANTS]
    if not wanted:
        return {}
    from ..inference.human_model import HumanModel
    from ..model.ttr import load_or_build

    thesis = HumanModel.thesis(load_or_build(progress=progress) if table is None else table, h=h)
    out = {"pf-thesis": thesis}
    if any(m != "pf-thesis" for m in wanted):
        if model is None:
            raise ValueError("the ablation methods need the pf model")
        from ..learn.fit_model import ablations

        ab = ablations(model, thesis)
        names = {
            "pf-no-habit": "no habit prior",
            "pf-no-persistence": "no habit persistence",
            "pf-no-goal-family": "no pass-through goals / preferred speed",
            "pf-no-proposals": "no motion proposals",
            "pf-no-grids": "no fitted grids / priors / walk",
            "pf-no-spread": "no calibrated spread",
            "pf-no-bank": "no noise bank",
            "pf-no-bank-noise": "no bank process noise",
            "pf-mean-point": "mean point forecast",
        }
        out.update({m: ab[k] for m, k in names.items()})
    return {m: out[m] for m in wanted}


def run_benchmark(
    data_dir,
    out=None,
    scenes=None,
    methods=METHODS,
    model: str = "fit",
    workers: int | None = None,
    scheduler: str | None = None,
    quick: bool = False,
    settings: BenchmarkConfig | None = None,
    protocol: BenchmarkProtocol = BenchmarkProtocol(),
    max_windows: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
    table=None,
    chunk_fn=score_chunk,
    figures: bool = True,
    command: str | None = None,
    fit_overrides: dict | None = None,
    fit_balance: bool = False,
) -> dict:
    """Run the standard ETH/UCY benchmark (see :mod:`navintent_torch.evaluation.benchmark`).

    Args:
        data_dir: the ETH/UCY folder (``<stem>.txt``, ``train/``, ``val/``).
        out: folder for ``benchmark.json``, ``benchmark.md`` and figures (None: write nothing).
        scenes: scene names (default all; a scene whose file is absent is skipped with a message).
        methods: any of :data:`~.runner.METHODS`.
        model: ``"fit"``, ``"thesis"`` or a saved model's path (:mod:`.models`), for ``pf``.
        workers: score on a local Dask cluster of this many worker processes.
        scheduler: or on the existing Dask cluster at this address.
        quick: a development run: :data:`QUICK_SETTINGS` and at most :data:`QUICK_MAX_WINDOWS`
            windows per scene.
        settings: sample counts etc. (default :class:`~.runner.BenchmarkConfig`, or the quick ones).
        protocol: the window protocol.
        max_windows: score at most this many windows per scene, evenly spread (not the benchmark;
            a window's numbers are those it has in the full run).
        progress: progress bars (one over windows).
        overwrite: replace an earlier ``benchmark.json`` in ``out``.
        table: the TTR table of the models (default: the cached default table).
        chunk_fn: the chunk function (:func:`~.runner.score_chunk`; tests wrap it).
        figures: draw the figures (with ``out``).
        command: the command line, recorded in the results and the report.
        fit_overrides: with ``model="fit"``: :class:`~navintent_torch.learn.fit_model.FitModelConfig`
            fields (e.g. the smaller search of ``fit-model --quick``).
        fit_balance: with ``model="fit"``: draw each fit's windows and tracks evenly from the
            training places (:func:`scene_model`'s ``balance``).

    Returns:
        The results dict (``protocol``, ``scenes``, ``average``, ``seconds``, ``timing``, ``machine``, ...).
    """
    t_start = time.perf_counter()
    machine = _machine()
    methods = tuple(dict.fromkeys(str(m).strip() for m in methods))
    bad = [m for m in methods if m not in METHODS and m not in PF_VARIANTS]
    if bad or not methods:
        raise ValueError(
            f"unknown or no methods {list(bad) or list(methods)}; choose from {', '.join(METHODS + PF_VARIANTS)} "
            f"(waca needs known goals and bf cannot forecast 12 steps: not part of the benchmark)"
        )
    if workers is not None and scheduler is not None:
        raise ValueError("give --workers or --scheduler, not both")
    if workers is not None or scheduler is not None:
        require_dask()
    if out is not None:
        out = check_output(out, overwrite)
    if any(is_pf(m) and m != "pf-thesis" for m in methods):
        model = check_model_spec(model)
    if settings is None:
        settings = QUICK_SETTINGS if quick else BenchmarkConfig()
    if quick and max_windows is None:
        max_windows = QUICK_MAX_WINDOWS
    if max_windows is not None and (
        isinstance(max_windows, bool) or not isinstance(max_windows, int) or max_windows < 1
    ):
        raise ValueError(f"max_windows must be a positive int, got {max_windows!r}")
    plans, skipped = plan_scenes(data_dir, scenes)
    for scene, why in skipped:
        print(f"benchmark: skipping scene {scene}: {why}", flush=True)
    if not plans:
        raise DataError(f"no scene to score in {data_dir} ({'; '.join(f'{s}: {w}' for s, w in skipped)})")

    # windows, fits and contexts
    t0 = time.perf_counter()
    shared_model = None
    if any(is_pf(m) for m in methods if m != "pf-thesis") and not model_is_per_scene(model):
        shared_model = scene_model(
            model, None, table=table, h=protocol.annotation_step, seed=settings.seed, progress=progress
        )
    contexts, tasks, info = {}, [], {}
    t_fit = 0.0
    for plan in plans:
        win = make_windows(plan.test_files, plan.scene, protocol, settings.seed)
        n_all = len(win)
        idx = _subsample(n_all, max_windows)
        if idx is not None:
            win = win.index(idx)
        tf = time.perf_counter()
        cv = cv_bank = None
        train = make_windows(plan.train_files, f"{plan.scene}-train", protocol, settings.seed)
        if "cv" in methods:
            cv = fit_cv_spread(train, protocol)
        if "cv-bank" in methods:
            cv_bank = fit_cv_spread(train, protocol, velocity="noise_bank")
        mdl = shared_model
        if any(is_pf(m) for m in methods if m != "pf-thesis") and mdl is None:
            mdl = scene_model(
                model,
                plan,
                table=table,
                h=protocol.annotation_step,
                seed=settings.seed,
                progress=progress,
                fit_overrides=fit_overrides,
                balance=fit_balance,
            )
        variants = _variants(methods, mdl, table, protocol.annotation_step, progress)
        t_fit += time.perf_counter() - tf
        contexts[plan.scene] = SceneContext(plan.scene, protocol, settings, methods, cv, mdl, variants, cv_bank)
        first = len(tasks)
        for c0 in range(0, len(win), settings.chunk_size):
            sl = slice(c0, min(len(win), c0 + settings.chunk_size))
            tasks.append((plan.scene, win.xy[sl].clone(), win.seeds[sl].clone()))
        info[plan.scene] = {
            "plan": plan,
            "windows": win,
            "n_all": n_all,
            "tasks": (first, len(tasks)),
            "train_windows": len(train),
            "cv": cv,
            "cv_bank": cv_bank,
            "model": mdl,
        }
    t_setup = time.perf_counter() - t0

    # scoring
    n_total = sum(len(i["windows"]) for i in info.values())
    executor = InProcessExecutor() if workers is None and scheduler is None else DaskExecutor(workers, scheduler)
    results = [None] * len(tasks)
    bar = None
    if progress:
        from ..utils.progress import progress_bar

        bar = progress_bar(total=n_total, desc="benchmark", unit="window")
    t1 = time.perf_counter()
    with executor:
        t_cluster = time.perf_counter() - t1
        exec_info = executor.info()
        t2 = time.perf_counter()
        for i, res in executor.run(chunk_fn, contexts, tasks):
            results[i] = res
            if bar is not None:
                bar.update(res["n"])
        t_score = time.perf_counter() - t2
    if bar is not None:
        bar.close()
    if any(r is None for r in results):
        raise RuntimeError("some chunks returned no result")

    # aggregate
    scenes_out = {}
    phases = {}
    for r in results:
        for k, v in r["seconds"].items():
            phases[k] = phases.get(k, 0.0) + v
    for scene, i in info.items():
        a, b = i["tasks"]
        merged = merge_chunks(results[a:b], methods)
        plan, win = i["plan"], i["windows"]
        scenes_out[scene] = {
            "n_windows": len(win),
            "n_windows_protocol": i["n_all"],
            "subsampled": len(win) != i["n_all"],
            "files": [p.name for p in plan.test_files],
            "windows_per_file": win_stats(i),
            "train_files": [f"{p.parent.name}/{p.name}" for p in plan.train_files],
            "missing_train_files": list(plan.missing_train),
            "train_windows": i["train_windows"],
            "methods": aggregate(merged, settings.best_of),
            "cv_spread": _spread_record(i["cv"]),
            "cv_bank_spread": _spread_record(i["cv_bank"]),
            "model": None if i["model"] is None else i["model"].describe(),
        }
    keys = [
        "ade",
        "fde",
        f"ade_best{settings.best_of}",
        f"fde_best{settings.best_of}",
        "kde_nll",
        "nll_final",
        "coverage90",
    ]
    average = {}
    for m in methods:
        average[m] = {}
        for k in keys:
            vals = [s["methods"][m][k] for s in scenes_out.values()]
            average[m][k] = None if any(v is None for v in vals) else float(np.mean(vals))
    total = time.perf_counter() - t_start
    try:
        machine["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    res = {
        "protocol": protocol.describe(),
        "settings": settings_dict(settings),
        "methods": list(methods),
        "point_forecast": {m: POINT_FORECAST["pf" if is_pf(m) else m] for m in methods},
        "model_spec": model if any(is_pf(m) and m != "pf-thesis" for m in methods) else None,
        "scenes": scenes_out,
        "average": average,
        "average_over": list(scenes_out),
        "skipped_scenes": [{"scene": s, "reason": w} for s, w in skipped],
        "quick": bool(quick),
        "max_windows": max_windows,
        "seconds": total,
        "timing": {
            "setup_s": t_setup,
            "fit_s": t_fit,
            "cluster_start_s": t_cluster,
            "scoring_wall_s": t_score,
            "windows": n_total,
            "windows_per_s": n_total / t_score if t_score > 0 else None,
            "chunks": len(tasks),
            "chunk_size": settings.chunk_size,
            "worker_seconds_by_phase": phases,
            "worker_cpu_s": sum(r.get("cpu_seconds", 0.0) for r in results),
            "cpu_s_per_window": sum(r.get("cpu_seconds", 0.0) for r in results) / max(n_total, 1),
        },
        "executor": exec_info,
        "machine": machine,
        "command": command,
    }
    if out is not None:
        from ..evaluation.benchmark.report import write_benchmark

        res = write_benchmark(res, out, figures=figures, command=command)
    return res


def win_stats(i: dict) -> dict:
    w = i["windows"]
    counts = np.bincount(w.file_index.numpy(), minlength=len(w.files))
    return {f: int(c) for f, c in zip(w.files, counts)}
