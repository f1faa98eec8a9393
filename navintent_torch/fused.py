"""A fused CPU kernel for the successor look-up of the TTR table (optional, built on first use).

:meth:`~navintent_torch.ttr.TTRTable.lookup_product` looks up the TTR of the
successors of many states under a product control set: one goal-frame position
per state (shared by every control), headings per turn rate and speeds per
acceleration. With ``grid_sample`` that is about 40 tensor operations around one
trilinear sample per control; this module does the same arithmetic in one C++
loop per state (warped position and speed coordinates, periodic heading,
conservative continuation outside the grid, the target ball), parallel over
states with ``at::parallel_for``. It is compiled with
``torch.utils.cpp_extension.load_inline`` the first time it is needed (about
30 s; cached by torch under ``~/.cache/torch_extensions``) and is used only for
CPU tensors of dtype float32 or float64 without autograd.

It falls back to the ``grid_sample`` path (:meth:`~navintent_torch.ttr.TTRTable.lookup`)
whenever it cannot be used: no C++ compiler, a failed build (reported once as a
warning), another device or dtype, or ``NAVINTENT_FUSED=0`` in the environment.
The two paths agree to float round-off (the kernel computes in double precision);
``tests/test_fused.py`` checks them against each other and against the plain
differentiable look-up.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import threading
import warnings

import torch

__all__ = ["fused_enabled", "load_kernel", "successor_lookup"]

_SOURCE = r"""
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <algorithm>
#include <cmath>
#include <vector>

template <typename T>
static void run(const T* vals, const T* px, const T* py, const T* th, const T* vv, T* out,
                int64_t P, int64_t NW, int64_t NA, int64_t J, int64_t L, int64_t N,
                double E, double xw, double vmax, double vw, double amax, double r) {
  // vals is the table in x-y-major order (N, N, J, L): the (heading, speed) block of one
  // x-y node is contiguous, so the successors of a state read a few contiguous runs
  const double sx = xw > 0 ? std::sinh(xw) / E : 0.0;
  const double sv = vw > 0 ? std::expm1(vw) / vmax : 0.0;
  const double dth = 2.0 * M_PI / (double)J;
  const int64_t JL = J * L;
  const double r2 = r * r;
  at::parallel_for(0, P, 256, [&](int64_t p0, int64_t p1) {
    std::vector<int64_t> l0(NA);
    std::vector<double> tl(NA), ev(NA), v2(NA);
    for (int64_t p = p0; p < p1; ++p) {
      // position (shared by every control): bilinear weights of the four x-y corners
      const double x = (double)px[p], y = (double)py[p];
      const double xc = std::min(std::max(x, -E), E), yc = std::min(std::max(y, -E), E);
      const double extra_d = std::hypot(x - xc, y - yc) / vmax;
      double gx = xw > 0 ? std::asinh(xc * sx) / xw : xc / E;
      double gy = xw > 0 ? std::asinh(yc * sx) / xw : yc / E;
      gx = std::min(std::max(gx, -1.0), 1.0);
      gy = std::min(std::max(gy, -1.0), 1.0);
      const double fx = (gx + 1.0) * 0.5 * (double)(N - 1), fy = (gy + 1.0) * 0.5 * (double)(N - 1);
      const int64_t ix = std::min(std::max((int64_t)std::floor(fx), (int64_t)0), N - 2);
      const int64_t iy = std::min(std::max((int64_t)std::floor(fy), (int64_t)0), N - 2);
      const double tx = fx - (double)ix, ty = fy - (double)iy;
      const double w00 = (1 - tx) * (1 - ty), w01 = (1 - tx) * ty, w10 = tx * (1 - ty), w11 = tx * ty;
      const T* c00 = vals + (ix * N + iy) * JL;
      const T* c01 = c00 + JL;
      const T* c10 = c00 + N * JL;
      const T* c11 = c10 + JL;
      const double pos2 = x * x + y * y;
      const bool near = pos2 <= r2;
      // speeds (one per acceleration)
      for (int64_t a = 0; a < NA; ++a) {
        const double v = (double)vv[p * NA + a];
        const double vc = std::min(std::max(v, 0.0), vmax);
        ev[a] = std::abs(v - vc) / amax;
        const double s = vw > 0 ? std::log1p(vc * sv) / vw : vc / vmax;
        const double fl = s * (double)(L - 1);
        l0[a] = std::min(std::max((int64_t)std::floor(fl), (int64_t)0), L - 2);
        tl[a] = fl - (double)l0[a];
        v2[a] = v * v;
      }
      // headings (one per turn rate), then every (turn rate, acceleration)
      for (int64_t w = 0; w < NW; ++w) {
        double ti = ((double)th[p * NW + w] + M_PI) / dth;
        ti -= std::floor(ti / (double)J) * (double)J;
        const int64_t j0 = std::min(std::max((int64_t)std::floor(ti), (int64_t)0), J - 1);
        const int64_t j1 = (j0 + 1) % J;
        const double fr = ti - (double)j0;
        const double wrapped = ti * dth - M_PI;
        const int64_t o0 = j0 * L, o1 = j1 * L;
        for (int64_t a = 0; a < NA; ++a) {
          const int64_t k0 = o0 + l0[a], k1 = o1 + l0[a];
          const double u = tl[a];
          // bilinear in x-y at the four (heading, speed) nodes, then linear in speed and heading
          const double a0 = w00 * c00[k0] + w01 * c01[k0] + w10 * c10[k0] + w11 * c11[k0];
          const double a1 = w00 * c00[k0 + 1] + w01 * c01[k0 + 1] + w10 * c10[k0 + 1] + w11 * c11[k0 + 1];
          const double b0 = w00 * c00[k1] + w01 * c01[k1] + w10 * c10[k1] + w11 * c11[k1];
          const double b1 = w00 * c00[k1 + 1] + w01 * c01[k1 + 1] + w10 * c10[k1 + 1] + w11 * c11[k1 + 1];
          const double h0 = a0 + u * (a1 - a0), h1 = b0 + u * (b1 - b0);
          double t = h0 + fr * (h1 - h0) + extra_d + ev[a];
          if (near && pos2 + wrapped * wrapped + v2[a] <= r2) t = 0.0;
          out[(p * NW + w) * NA + a] = (T)t;
        }
      }
    }
  });
}

torch::Tensor successor_lookup(torch::Tensor vals, torch::Tensor px, torch::Tensor py, torch::Tensor th,
                               torch::Tensor vv, double E, double xw, double vmax, double vw, double amax,
                               double r) {
  TORCH_CHECK(vals.dim() == 4 && vals.is_contiguous(), "values must be a contiguous (N, N, J, L) tensor");
  TORCH_CHECK(px.dim() == 1 && py.sizes() == px.sizes() && th.dim() == 2 && vv.dim() == 2 &&
              th.size(0) == px.size(0) && vv.size(0) == px.size(0), "bad shapes");
  TORCH_CHECK(px.is_contiguous() && py.is_contiguous() && th.is_contiguous() && vv.is_contiguous(),
              "inputs must be contiguous");
  TORCH_CHECK(vals.scalar_type() == px.scalar_type() && px.scalar_type() == py.scalar_type() &&
              px.scalar_type() == th.scalar_type() && px.scalar_type() == vv.scalar_type(), "dtypes differ");
  const int64_t P = px.size(0), NW = th.size(1), NA = vv.size(1);
  const int64_t N = vals.size(0), J = vals.size(2), L = vals.size(3);
  TORCH_CHECK(vals.size(1) == N && N >= 2 && L >= 2 && J >= 1, "bad table shape");
  auto out = torch::empty({P, NW, NA}, px.options());
  AT_DISPATCH_FLOATING_TYPES(px.scalar_type(), "successor_lookup", [&] {
    run<scalar_t>(vals.data_ptr<scalar_t>(), px.data_ptr<scalar_t>(), py.data_ptr<scalar_t>(),
                  th.data_ptr<scalar_t>(), vv.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(),
                  P, NW, NA, J, L, N, E, xw, vmax, vw, amax, r);
  });
  return out;
}
"""

# torch caches builds by name: the name carries the source version, the torch version and the torch
# installation (a build is never loaded by another torch, and two environments do not rebuild each
# other's copy in turn)
_NAME = ("navintent_fused_lookup_v2_torch_" + "".join(c if c.isalnum() else "_" for c in torch.__version__)
         + "_" + hashlib.sha1(os.path.dirname(os.path.abspath(torch.__file__)).encode()).hexdigest()[:8])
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
            if shutil.which(os.environ.get("CXX", "c++")) is None:
                raise RuntimeError("no C++ compiler found")
            from torch.utils import cpp_extension
            from torch.utils.cpp_extension import load_inline
            try:  # say why the first call pauses (torch's build cache decides whether it compiles)
                build_dir = cpp_extension._get_build_directory(_NAME, False)
                fresh = not os.path.exists(os.path.join(build_dir, f"{_NAME}.so"))
            except Exception:  # noqa: BLE001
                fresh = False
            if fresh:
                print("navintent: building the fused TTR look-up (once, about 30 s; NAVINTENT_FUSED=0 skips it)",
                      file=sys.stderr, flush=True)
            _KERNEL = load_inline(name=_NAME, cpp_sources=[_SOURCE],
                                  functions=["successor_lookup"], extra_cflags=["-O3", "-fopenmp"],
                                  extra_ldflags=["-fopenmp"], verbose=verbose)
        except Exception as exc:  # noqa: BLE001 - any build problem means: use grid_sample
            warnings.warn(f"navintent: the fused TTR look-up could not be built ({exc}); "
                          "using grid_sample instead", RuntimeWarning, stacklevel=2)
            _KERNEL = None
        _TRIED = True
    return _KERNEL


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
    vals = table.values
    if (vals.device.type != "cpu" or any(t.device.type != "cpu" for t in (x, y, theta, v))
            or vals.dtype not in (torch.float32, torch.float64) or not fused_enabled()
            or (torch.is_grad_enabled() and any(t.requires_grad for t in (x, y, theta, v, vals)))):
        return None
    kernel = load_kernel()
    if kernel is None:
        return None
    dt = vals.dtype
    lead = torch.broadcast_shapes(x.shape, y.shape, theta.shape[:-1], v.shape[:-1])
    nw, na = theta.shape[-1], v.shape[-1]
    px = x.to(dt).expand(lead).reshape(-1).contiguous()
    py = y.to(dt).expand(lead).reshape(-1).contiguous()
    th = theta.to(dt).expand(lead + (nw,)).reshape(-1, nw).contiguous()
    vv = v.to(dt).expand(lead + (na,)).reshape(-1, na).contiguous()
    s = table.settings
    out = kernel.successor_lookup(_xy_major(table), px, py, th, vv, float(s.extent), float(s.xy_warp),
                                  float(s.v_max), float(s.v_warp), float(s.a_max), float(s.target_radius))
    return out.reshape(lead + (nw, na))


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
