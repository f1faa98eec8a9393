"""Building and loading the fused C++ kernels (``fused_kernels.cpp`` beside this file).

The kernels are compiled with ``torch.utils.cpp_extension.load_inline`` the first time they are
needed (about 30 s; cached by torch under ``~/.cache/torch_extensions``, one build per source,
flags, CPU and torch installation): for the CPU at hand (``-march=native``), else for the
compiler's default target, else without OpenMP (:data:`_ATTEMPTS`). A failed build (no C++
compiler, a compiler error) is reported once as a ``RuntimeWarning``; the callers then use their
tensor paths. ``NAVINTENT_FUSED=0`` in the environment switches the kernels off.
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

__all__ = ["fused_enabled", "load_kernel", "kernel_available"]


_SOURCE_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fused_kernels.cpp")
_FUNCTIONS = ["successor_lookup", "filter_terms", "pf_step", "simd_math"]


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
            warnings.warn(
                f"navintent: the fused kernels could not be built ({exc}); "
                "using grid_sample and tensor operations instead",
                RuntimeWarning,
                stacklevel=2,
            )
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
            print(
                "navintent: building the fused TTR kernels (once, about 30 s; NAVINTENT_FUSED=0 skips them)",
                file=sys.stderr,
                flush=True,
            )
            announced = True
        try:
            return load_inline(
                name=name,
                cpp_sources=[source],
                functions=_FUNCTIONS,
                extra_cflags=flags,
                extra_ldflags=["-fopenmp"] if "-fopenmp" in extra else [],
                verbose=verbose,
            )
        except Exception as exc:  # noqa: BLE001
            errors.append(f"[{' '.join(flags)}] {_build_error(exc)}")
    raise RuntimeError("; ".join(errors))


def _build_error(exc: Exception) -> str:
    """The compiler's error lines of a failed build (torch's message ends with ninja's last line)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    found = [ln for ln in lines if "error" in ln.lower() and not ln.lower().startswith(("ninja:", "error building"))]
    pick = found[:3] or lines[-1:] or [type(exc).__name__]
    return " | ".join(ln[:300] for ln in pick)


def kernel_available() -> bool:
    """Whether the kernels may be used (``NAVINTENT_FUSED`` is not ``0``) and could be built;
    builds them if needed."""
    return fused_enabled() and load_kernel() is not None
