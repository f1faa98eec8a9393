"""Fused CPU kernels for the TTR look-up and the filter's likelihood step (optional, built on first use).

Two kernels, both in ``fused_kernels.cpp`` beside this file:

* :func:`successor_lookup`, behind :meth:`~navintent_torch.ttr.TTRTable.lookup_product`: the
  TTR of the successors of many states under a product control set (one goal-frame position per
  state, shared by every control, headings per turn rate, speeds per acceleration). With
  ``grid_sample`` that is about 40 tensor operations around one trilinear sample per control; the
  kernel does the same arithmetic (warped position and speed coordinates, periodic heading,
  conservative continuation outside the grid, the target ball) in one loop per state.
* :func:`filter_terms`, used by :meth:`~navintent_torch.filter.IntentFilter.update`: per
  trajectory, the goal frames, the successor look-ups, the advantages ``A = Q - max Q`` per
  discount, ``exp(beta A)`` per optimality, the normalizers, the log-likelihood of the observed
  control and the predictive control distribution, in one pass over each trajectory with the
  exponentials vectorized (SIMD), so that the ``(B, G, Nb, Ng, U)`` terms never go to memory. The
  tensor path it replaces is ``IntentFilter._terms``.

Both run in parallel over states or trajectories on torch's threads (chunks handed out one at a
time). They are compiled with ``torch.utils.cpp_extension.load_inline`` the first time they are
needed (about 30 s; cached by torch under ``~/.cache/torch_extensions``, one build per source,
flags, CPU and torch installation): for the CPU at hand (``-march=native``), else for the
compiler's default target, else without OpenMP (:data:`_ATTEMPTS`). They are used only for CPU
tensors of dtype float32 or float64 without autograd, and only for the package's own classes (a
subclass that changes the value or the look-up gets the tensor paths, which call its methods).

They fall back to the tensor paths whenever they cannot be used: no C++ compiler, a failed build
(reported once as a warning), another device or dtype, a policy on another value (e.g.
:class:`~navintent_torch.residual.ResidualPolicy`), or ``NAVINTENT_FUSED=0`` in the environment.
The paths agree to float round-off (the look-up computes in double precision; the likelihood step
in the tensors' dtype, with an ``expm1`` free of cancellation for the advantages);
``tests/test_fused.py`` checks them against each other and against the plain differentiable look-up.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import sys
import threading
import warnings

import torch

__all__ = ["fused_enabled", "load_kernel", "successor_lookup", "successor_lookup_available", "filter_terms",
           "filter_terms_available"]

_SOURCE_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fused_kernels.cpp")
_FUNCTIONS = ["successor_lookup", "filter_terms", "simd_math"]


def _cpu_flags() -> str:
    """The CPU's instruction-set flags (the build targets the CPU it runs on), '' where unknown."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform
    return platform.machine() + platform.processor()


def _build_name(source: str) -> str:
    """torch caches builds by name: the name carries ``source`` (the code and the flags), the CPU
    (a build may use ``-march=native``), the torch version and the torch installation (a build is never loaded by
    another torch or on another CPU, and two environments do not rebuild each other's copy in turn)."""
    key = hashlib.sha1((source + "\0" + _cpu_flags()).encode()).hexdigest()[:10]
    ver = "".join(c if c.isalnum() else "_" for c in torch.__version__)
    where = hashlib.sha1(os.path.dirname(os.path.abspath(torch.__file__)).encode()).hexdigest()[:8]
    return f"navintent_fused_{key}_torch_{ver}_{where}"


_KERNEL = None
_TRIED = False
_LOCK = threading.Lock()


def fused_enabled() -> bool:
    """Whether the environment allows the fused kernel (``NAVINTENT_FUSED`` is not ``0``)."""
    return os.environ.get("NAVINTENT_FUSED", "1").strip().lower() not in ("0", "false", "no", "off")


def load_kernel(verbose: bool = False):
    """The compiled extension module, building it on first use; ``None`` if it cannot be built.

    A failed build is reported once as a ``RuntimeWarning`` and not retried in this process.
    """
    global _KERNEL, _TRIED
    if _TRIED:
        return _KERNEL
    with _LOCK:
        if _TRIED:
            return _KERNEL
        try:
            cxx = shlex.split(os.environ.get("CXX", "c++") or "c++")
            if not cxx or shutil.which(cxx[0]) is None:
                raise RuntimeError(f"no C++ compiler found ({os.environ.get('CXX', 'c++')!r})")
            with open(_SOURCE_FILE) as f:
                source = f.read()
            _KERNEL = _build(source, verbose)
        except Exception as exc:  # noqa: BLE001 - any build problem means: use the tensor paths
            warnings.warn(f"navintent: the fused kernels could not be built ({exc}); "
                          "using grid_sample and tensor operations instead", RuntimeWarning, stacklevel=2)
            _KERNEL = None
        _TRIED = True
    return _KERNEL


_ATTEMPTS = (["-march=native", "-fopenmp"], ["-fopenmp"], [])
"""Compiler flags tried in turn (after ``-O3 -fno-math-errno``): for this CPU, for the compiler's
default target, and without OpenMP (e.g. a compiler that refuses ``-fopenmp``; the kernels then
run on one thread)."""


def _build(source: str, verbose: bool):
    """Compile (or load from torch's cache) the extension with the first of :data:`_ATTEMPTS` that
    the compiler accepts; raises ``RuntimeError`` with each attempt's compiler errors if none does."""
    from torch.utils import cpp_extension
    from torch.utils.cpp_extension import load_inline
    errors = []
    announced = False
    for extra in _ATTEMPTS:
        flags = ["-O3", "-fno-math-errno"] + extra
        name = _build_name(source + " ".join(flags))
        try:  # say why the first call pauses (torch's build cache decides whether it compiles)
            build_dir = cpp_extension._get_build_directory(name, False)
            fresh = not os.path.exists(os.path.join(build_dir, f"{name}.so"))
        except Exception:  # noqa: BLE001
            fresh = False
        if fresh and not announced:
            print("navintent: building the fused TTR kernels (once, about 30 s; NAVINTENT_FUSED=0 skips them)",
                  file=sys.stderr, flush=True)
            announced = True
        try:
            return load_inline(name=name, cpp_sources=[source], functions=_FUNCTIONS, extra_cflags=flags,
                               extra_ldflags=["-fopenmp"] if "-fopenmp" in extra else [], verbose=verbose)
        except Exception as exc:  # noqa: BLE001
            errors.append(f"[{' '.join(flags)}] {_build_error(exc)}")
    raise RuntimeError("; ".join(errors))


def _build_error(exc: Exception) -> str:
    """The compiler's error lines of a failed build (torch's message ends with ninja's last line)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    found = [ln for ln in lines if "error" in ln.lower() and not ln.lower().startswith(("ninja:", "error building"))]
    pick = found[:3] or lines[-1:] or [type(exc).__name__]
    return " | ".join(ln[:300] for ln in pick)


def successor_lookup(table, x: torch.Tensor, y: torch.Tensor, theta: torch.Tensor, v: torch.Tensor):
    """The fused look-up of :meth:`~navintent_torch.ttr.TTRTable.lookup_product`, or ``None`` where
    it does not apply (then the caller uses ``grid_sample``).

    Args:
        table: the :class:`~navintent_torch.ttr.TTRTable`.
        x, y: ``(...)`` goal-frame positions (m), one per state.
        theta: ``(..., Nw)`` goal-frame headings (rad), any real value.
        v: ``(..., Na)`` speeds (m/s).

    Returns:
        ``(..., Nw, Na)`` TTR (s), or ``None``.
    """
    inputs = (x, y, theta, v)
    if any(t.device.type != "cpu" for t in inputs) or _needs_grad(inputs + (table.values,)):
        return None
    kernel = _kernel_for(table)
    if kernel is None:
        return None
    dt = table.values.dtype
    lead = torch.broadcast_shapes(x.shape, y.shape, theta.shape[:-1], v.shape[:-1])
    nw, na = theta.shape[-1], v.shape[-1]
    px = x.to(dt).expand(lead).reshape(-1).contiguous()
    py = y.to(dt).expand(lead).reshape(-1).contiguous()
    th = theta.to(dt).expand(lead + (nw,)).reshape(-1, nw).contiguous()
    vv = v.to(dt).expand(lead + (na,)).reshape(-1, na).contiguous()
    out = kernel.successor_lookup(_xy_major(table), px, py, th, vv, *_geometry(table))
    return out.reshape(lead + (nw, na))


def _needs_grad(tensors) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def _kernel_for(table):
    """The compiled kernels if they compute ``table``'s look-ups (the class's own look-up, float32 or
    float64 values on the CPU, fused kernels allowed; builds them if needed), else ``None``."""
    vals = table.values
    if (not _plain_table(table) or vals.device.type != "cpu" or vals.dtype not in (torch.float32, torch.float64)
            or not fused_enabled()):
        return None
    return load_kernel()


def _geometry(table) -> tuple[float, ...]:
    """The table's geometry as the kernels take it: extent (m), x-y warp, v_max (m/s), speed warp,
    a_max (m/s^2), target radius."""
    s = table.settings
    return (float(s.extent), float(s.xy_warp), float(s.v_max), float(s.v_warp), float(s.a_max),
            float(s.target_radius))


def _xy_major(table) -> torch.Tensor:
    """``(N, N, J, L)`` contiguous copy of the table's values (x, y, heading, speed), cached on the
    table and rebuilt when ``values`` is replaced or changed by a tensor operation (its version
    counter); writes through ``values.data`` or a NumPy view are not seen (as for
    :meth:`~navintent_torch.ttr.TTRTable._pair_volume`)."""
    vals = table.values
    key = (vals.data_ptr(), vals._version, vals.dtype, tuple(vals.shape))
    cache = getattr(table, "_xy_major_cache", None)
    if cache is None or cache[0] != key:
        cache = (key, vals.permute(2, 3, 0, 1).contiguous())
        table._xy_major_cache = cache
    return cache[1]


def _plain_table(table) -> bool:
    """A :class:`~navintent_torch.ttr.TTRTable` whose look-up is the class's own (a subclass that
    changes the look-up gets the tensor paths, which call its methods)."""
    from .ttr import TTRTable
    cls = type(table)
    return isinstance(table, TTRTable) and all(getattr(cls, m) is getattr(TTRTable, m) for m in
                                               ("lookup_product", "lookup", "_lookup_fast", "forward"))


def _fused_table(policy):
    """The TTR table of ``policy`` when the fused Bayes step computes its policy's numbers (the TTR
    policy itself over a product control set, the table's own look-up), else ``None``."""
    from .policy import BoltzmannPolicy
    from .value import QFunction

    cls = type(policy)
    if (not isinstance(policy, BoltzmannPolicy) or cls.advantages is not BoltzmannPolicy.advantages
            or cls.advantages_grid is not BoltzmannPolicy.advantages_grid):
        return None
    q = policy.q
    if (not isinstance(q, QFunction) or type(q).ttr_next is not QFunction.ttr_next
            or type(q)._ttr_successors is not QFunction._ttr_successors or not q._product):
        return None
    table = q.table
    if not _plain_table(table):
        return None
    return table


def successor_lookup_available(table) -> bool:
    """Whether :meth:`~navintent_torch.ttr.TTRTable.lookup_product` of ``table`` runs the fused
    look-up (without autograd); builds the kernels if needed."""
    return _kernel_for(table) is not None


def filter_terms_available(policy) -> bool:
    """Whether :meth:`~navintent_torch.filter.IntentFilter.update` with ``policy`` runs the fused
    Bayes step (:func:`filter_terms`) for beliefs in the table's dtype on the CPU; builds the kernels
    if needed."""
    table = _fused_table(policy)
    return table is not None and _kernel_for(table) is not None


def filter_terms(policy, states: torch.Tensor, goals: torch.Tensor, betas: torch.Tensor, gammas: torch.Tensor,
                 log_w: torch.Tensor, idx: torch.Tensor, log_wc: torch.Tensor):
    """The Bayes step of one filter update in one fused pass, or ``None`` where the kernel does
    not apply (then the filter uses its tensor path, ``IntentFilter._terms``, which computes the
    same numbers).

    Per trajectory, goal and control: the successor in the goal's frame and its TTR; per discount the
    advantages ``A = Q - max Q``; per optimality ``exp(beta A)`` and its normalizer ``Z``; then the
    likelihood of the observed control, the posterior and the predictive. Nothing of size
    ``(B, G, Nb, Ng, U)`` is written to memory: each trajectory's terms stay in cache.

    Args:
        policy: the :class:`~navintent_torch.policy.BoltzmannPolicy` (applies when it is the TTR
            policy itself, not a subclass with another value, over a product control set).
        states: ``(B, 4)`` world-frame states (m, m, rad, m/s), checked finite by the caller.
        goals: ``(B, G, 3)`` goal poses (m, m, rad).
        betas: ``(Nb,)`` optimalities (>= 0); gammas: ``(Ng,)`` discounts in (0, 1].
        log_w: ``(B, G, Nb, Ng)`` log-weights of the belief before the update.
        idx: ``(B, C)`` int64 indices of the observed control's grid corners; ``log_wc (B, C)``
            their log-weights (the control's likelihood is ``sum_c w_c P(u_c | hypothesis)``).

    Returns:
        ``(log_w_post, pbar, ess)``: ``log_w_post (B, G, Nb, Ng)`` the posterior log-weights
        (normalized per trajectory), ``pbar (B, U)`` the predictive control distribution before the
        update, ``sum_hypotheses exp(log_w) P(u | hypothesis)``, and ``ess (B,)`` the effective
        sample size ``1 / sum_g m_g^2`` of the posterior's goal marginal ``m``; or ``None``.

    Raises:
        ValueError: goals with NaN/inf, a beta < 0 or a gamma outside (0, 1] (as the tensor path).
    """
    from .dynamics import V_MAX, check_states
    from .policy import _check_beta, _check_gamma

    table = _fused_table(policy)
    if table is None:
        return None
    q = policy.q
    tensors = (states, goals, log_w, log_wc)
    if (any(t.device.type != "cpu" or t.dtype != table.values.dtype for t in tensors) or idx.device.type != "cpu"
            or _needs_grad(tensors + (table.values,))):
        return None
    kernel = _kernel_for(table)
    if kernel is None:
        return None
    check_states(states, "states", 4)
    check_states(goals, "goals", 3)
    betas = _check_beta(torch.as_tensor(betas).detach().to("cpu", torch.float64).reshape(-1))
    gammas = _check_gamma(torch.as_tensor(gammas).detach().to("cpu", torch.float64).reshape(-1))
    log_w_post, pbar, ess = kernel.filter_terms(
        _xy_major(table), states.contiguous(), goals.contiguous(), torch.cos(goals[..., 2]).contiguous(),
        torch.sin(goals[..., 2]).contiguous(), q._omegas.detach().to(torch.float64).contiguous(),
        q._accels.detach().to(torch.float64).contiguous(), gammas.contiguous(), betas.contiguous(),
        log_w.contiguous(), idx.to(torch.int64).contiguous(), log_wc.contiguous(), float(q.h), float(V_MAX),
        *_geometry(table))
    return log_w_post, pbar, ess
