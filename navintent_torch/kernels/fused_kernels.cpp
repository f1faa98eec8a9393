// Fused CPU kernels of navintent_torch (see fused.py, which builds this file with load_inline).
//
// successor_lookup: the TTR of the successors of many states under a product control set.
// filter_terms:     the intent filter's Bayes step for a batch of trajectories: goal frames,
//                   successor look-ups, advantages per discount, exp(beta A) per optimality, the
//                   normalizers, the log-likelihood of the observed control, the normalized posterior,
//                   the predictive control distribution and the goal marginal's ESS, in one pass
//                   over each trajectory (everything stays in cache).
// pf_step:          one step of the particle forecast for a batch of particles in their goals'
//                   frames: successor look-ups, advantages for the particle's discount, p0(u) exp(beta A)
//                   (with the habit prior's row), the inverse-CDF draw of a control and the Euler step.
// simd_math:        the SIMD exp, expm1 and log on a tensor, for their tests.
//
// The table is passed in x-y-major order (N, N, J, L): the (heading, speed) block of one x-y node is
// contiguous, so the successors of a state read a few contiguous runs.
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

namespace {

// ---------------------------------------------------------------------------------------------
// The table's geometry and the look-up of one successor set
// ---------------------------------------------------------------------------------------------
// target: 0 = the goal pose at rest (the ball |(x, y, wrap theta, v)| <= r), 1 = the goal position
// (the disc |(x, y)| <= r, any heading and speed: a pass-through goal)
struct Geometry {
  int64_t N, J, L;
  double E, xw, vmax, vw, amax, r, sx, sv, dth, r2, inv_dth, inv_J;
  int target;
};

Geometry make_geometry(int64_t N, int64_t J, int64_t L, double E, double xw, double vmax, double vw,
                       double amax, double r, double target) {
  Geometry g;
  g.N = N; g.J = J; g.L = L; g.E = E; g.xw = xw; g.vmax = vmax; g.vw = vw; g.amax = amax; g.r = r;
  g.target = target != 0.0 ? 1 : 0;
  g.sx = xw > 0 ? std::sinh(xw) / E : 0.0;
  g.sv = vw > 0 ? std::expm1(vw) / vmax : 0.0;
  g.dth = 2.0 * M_PI / (double)J;
  g.r2 = r * r;
  g.inv_dth = (double)J / (2.0 * M_PI);
  g.inv_J = 1.0 / (double)J;
  return g;
}

// the speed part of a look-up (one per acceleration): lower node, fraction, the conservative
// continuation beyond the speed range, and v^2 for the target ball
struct SpeedPart {
  std::vector<int64_t> l0;
  std::vector<double> tl, ev, v2;
  explicit SpeedPart(int64_t na) : l0(na), tl(na), ev(na), v2(na) {}
  template <typename S>
  void set(const Geometry& g, const S* vv, int64_t na) {
    for (int64_t a = 0; a < na; ++a) {
      const double v = (double)vv[a];
      const double vc = std::min(std::max(v, 0.0), g.vmax);
      ev[a] = std::abs(v - vc) / g.amax;
      const double s = g.vw > 0 ? std::log1p(vc * g.sv) / g.vw : vc / g.vmax;
      const double fl = s * (double)(g.L - 1);
      l0[a] = std::min(std::max((int64_t)std::floor(fl), (int64_t)0), g.L - 2);
      tl[a] = fl - (double)l0[a];
      v2[a] = v * v;
    }
  }
};

// TTR of the NW x NA successors at goal-frame position (x, y) (shared by every control), headings
// th[w] (any real value) and the speed part sp: out[w * NA + a]
template <typename T, typename S, typename O>
inline void lookup_successors(const T* vals, const Geometry& g, double x, double y, const S* th,
                              const SpeedPart& sp, int64_t NW, int64_t NA, O* out) {
  const int64_t N = g.N, J = g.J, L = g.L, JL = J * L;
  const double E = g.E;
  const double xc = std::min(std::max(x, -E), E), yc = std::min(std::max(y, -E), E);
  const double extra_d = std::hypot(x - xc, y - yc) / g.vmax;
  double gx = g.xw > 0 ? std::asinh(xc * g.sx) / g.xw : xc / E;
  double gy = g.xw > 0 ? std::asinh(yc * g.sx) / g.xw : yc / E;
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
  const bool near = pos2 <= g.r2;
  for (int64_t w = 0; w < NW; ++w) {
    double ti = ((double)th[w] + M_PI) * g.inv_dth;
    ti -= std::floor(ti * g.inv_J) * (double)J;  // [0, J]; J itself (round-off) interpolates to node 0
    const int64_t j0 = std::min(std::max((int64_t)std::floor(ti), (int64_t)0), J - 1);
    const int64_t j1 = j0 + 1 == J ? 0 : j0 + 1;
    const double fr = ti - (double)j0;
    const double wrapped = ti * g.dth - M_PI;
    const int64_t o0 = j0 * L, o1 = j1 * L;
    for (int64_t a = 0; a < NA; ++a) {
      const int64_t k0 = o0 + sp.l0[a], k1 = o1 + sp.l0[a];
      const double u = sp.tl[a];
      // bilinear in x-y at the four (heading, speed) nodes, then linear in speed and heading
      const double a0 = w00 * c00[k0] + w01 * c01[k0] + w10 * c10[k0] + w11 * c11[k0];
      const double a1 = w00 * c00[k0 + 1] + w01 * c01[k0 + 1] + w10 * c10[k0 + 1] + w11 * c11[k0 + 1];
      const double b0 = w00 * c00[k1] + w01 * c01[k1] + w10 * c10[k1] + w11 * c11[k1];
      const double b1 = w00 * c00[k1 + 1] + w01 * c01[k1 + 1] + w10 * c10[k1 + 1] + w11 * c11[k1 + 1];
      const double h0 = a0 + u * (a1 - a0), h1 = b0 + u * (b1 - b0);
      double t = h0 + fr * (h1 - h0) + extra_d + sp.ev[a];
      if (near && (g.target == 1 || pos2 + wrapped * wrapped + sp.v2[a] <= g.r2)) t = 0.0;
      out[w * NA + a] = (O)t;
    }
  }
}

// f(begin, end) over [0, n) in chunks handed out one at a time to torch's threads: a thread that
// is slowed down (a shared machine) takes fewer chunks instead of holding up the whole call
template <typename F>
void parallel_chunks(int64_t n, int64_t chunk, const F& f) {
  if (n <= 0) return;
  const int64_t nchunks = (n + chunk - 1) / chunk;
  std::atomic<int64_t> next(0);
  const int64_t workers = std::min<int64_t>(at::get_num_threads(), nchunks);
  at::parallel_for(0, workers, 1, [&](int64_t, int64_t) {
    for (int64_t c = next.fetch_add(1); c < nchunks; c = next.fetch_add(1))
      f(c * chunk, std::min(n, (c + 1) * chunk));
  });
}

template <typename T>
void successor_lookup_run(const T* vals, const Geometry& g, const T* px, const T* py, const T* th,
                          const T* vv, T* out, int64_t P, int64_t NW, int64_t NA) {
  parallel_chunks(P, 256, [&](int64_t p0, int64_t p1) {
    SpeedPart sp(NA);
    for (int64_t p = p0; p < p1; ++p) {
      sp.set(g, vv + p * NA, NA);
      lookup_successors(vals, g, (double)px[p], (double)py[p], th + p * NW, sp, NW, NA, out + p * NW * NA);
    }
  });
}

// ---------------------------------------------------------------------------------------------
// Short SIMD vectors (GCC/Clang vector extensions, 64 bytes: one AVX-512 register, or split by the
// compiler into narrower ones) with exp and log accurate to a few units in the last place
// ---------------------------------------------------------------------------------------------
template <typename T> struct Vec;
template <> struct Vec<float> {
  typedef float V __attribute__((vector_size(64)));
  typedef int32_t I __attribute__((vector_size(64)));
  static constexpr int W = 16;
  static constexpr float lo = -87.0f, hi = 88.0f;         // exp: below lo -> 0 (float32 normals end at -87.3)
  static constexpr float magic = 12582912.0f;              // 1.5 * 2^23: adding it rounds to an integer
  static constexpr float ln2hi = 0.693359375f, ln2lo = -2.12194440e-4f;
  static constexpr int ndeg = 7;                            // Taylor degree on |r| <= ln2 / 2: error < 6e-9
  static constexpr int nlog = 5;                            // atanh series terms for log
  static constexpr int mant = 23, bias = 127;
  static constexpr int32_t mant_mask = 0x007fffff, one_bits = 0x3f800000;
};
template <> struct Vec<double> {
  typedef double V __attribute__((vector_size(64)));
  typedef int64_t I __attribute__((vector_size(64)));
  static constexpr int W = 8;
  static constexpr double lo = -708.0, hi = 709.0;
  static constexpr double magic = 6755399441055744.0;      // 1.5 * 2^52
  static constexpr double ln2hi = 6.93147180369123816490e-01, ln2lo = 1.90821492927058770002e-10;
  static constexpr int ndeg = 13;                           // error < 1e-17
  static constexpr int nlog = 11;
  static constexpr int mant = 52, bias = 1023;
  static constexpr int64_t mant_mask = 0x000fffffffffffffLL, one_bits = 0x3ff0000000000000LL;
};

template <typename T>
inline typename Vec<T>::V vload(const T* p) {
  typename Vec<T>::V v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
template <typename T>
inline void vstore(T* p, typename Vec<T>::V v) { std::memcpy(p, &v, sizeof v); }
template <typename T>
inline typename Vec<T>::V vset(T s) {
  typename Vec<T>::V v = {};
  return v + s;
}
template <typename T>
inline T hsum(typename Vec<T>::V v) {  // pairwise: log2(W) dependent additions, not W
  T a[Vec<T>::W];
  std::memcpy(a, &v, sizeof a);
  for (int w = Vec<T>::W / 2; w >= 1; w /= 2)
    for (int i = 0; i < w; ++i) a[i] += a[i + w];
  return a[0];
}

template <typename T>
inline T hmin(typename Vec<T>::V v) {
  T m = v[0];
  for (int i = 1; i < Vec<T>::W; ++i) m = v[i] < m ? v[i] : m;
  return m;
}
template <typename T>
inline T hmax(typename Vec<T>::V v) {
  T m = v[0];
  for (int i = 1; i < Vec<T>::W; ++i) m = v[i] > m ? v[i] : m;
  return m;
}

// x = n ln2 + r with |r| <= ln2/2 for x clamped to [lo, hi]: returns r, sets scale = 2^n
template <typename T>
inline typename Vec<T>::V reduce_exp(typename Vec<T>::V x, typename Vec<T>::V& scale) {
  typedef Vec<T> C;
  typedef typename C::V V;
  typedef typename C::I I;
  const V lo = vset<T>(C::lo), hi = vset<T>(C::hi);
  V xc = x < lo ? lo : x;
  xc = xc > hi ? hi : xc;
  const V n = (xc * (T)1.4426950408889634 + C::magic) - C::magic;  // round to the nearest integer
  const V r = (xc - n * C::ln2hi) - n * C::ln2lo;
  scale = (V)((__builtin_convertvector(n, I) + C::bias) << C::mant);
  return r;
}

// q(r) = (exp(r) - 1) / r = sum_k r^k / (k+1)!, k < ndeg (Horner)
template <typename T>
inline typename Vec<T>::V exp_tail(typename Vec<T>::V r) {
  typedef Vec<T> C;
  T coef[C::ndeg];  // 1/(k+1)!
  coef[0] = 1;
  for (int k = 1; k < C::ndeg; ++k) coef[k] = coef[k - 1] / (T)(k + 1);
  typename C::V q = vset<T>(coef[C::ndeg - 1]);
  for (int k = C::ndeg - 2; k >= 0; --k) q = q * r + coef[k];
  return q;
}

// exp(x) = 2^n (1 + r q(r)); 0 below lo, NaN stays NaN
template <typename T>
inline typename Vec<T>::V vexp(typename Vec<T>::V x) {
  typename Vec<T>::V scale;
  const typename Vec<T>::V r = reduce_exp<T>(x, scale);
  return x < vset<T>(Vec<T>::lo) ? vset<T>(0) : (exp_tail<T>(r) * r + (T)1) * scale;
}

// expm1(x) = 2^n r q(r) + (2^n - 1): no cancellation for small |x| (n = 0); -1 below lo
template <typename T>
inline typename Vec<T>::V vexpm1(typename Vec<T>::V x) {
  typename Vec<T>::V scale;
  const typename Vec<T>::V r = reduce_exp<T>(x, scale);
  return x < vset<T>(Vec<T>::lo) ? vset<T>(-1) : scale * (exp_tail<T>(r) * r) + (scale - (T)1);
}

// log(x) for positive normal x: x = 2^e m, m in [sqrt(1/2), sqrt(2)), log m = 2 atanh((m-1)/(m+1))
template <typename T>
inline typename Vec<T>::V vlog(typename Vec<T>::V x) {
  typedef Vec<T> C;
  typedef typename C::V V;
  typedef typename C::I I;
  const I bits = (I)x;
  I e = (bits >> C::mant) - C::bias;
  V m = (V)((bits & C::mant_mask) | C::one_bits);  // [1, 2)
  const auto big = m > vset<T>((T)1.4142135623730951);
  m = big ? m * (T)0.5 : m;
  e = big ? e + 1 : e;
  const V s = (m - (T)1) / (m + (T)1);
  const V s2 = s * s;
  V p = vset<T>((T)1 / (T)(2 * C::nlog + 1));
  for (int k = C::nlog - 1; k >= 0; --k) p = p * s2 + (T)1 / (T)(2 * k + 1);
  return __builtin_convertvector(e, V) * (T)0.6931471805599453 + (T)2 * s * p;
}

inline int64_t round_up(int64_t n, int64_t w) { return (n + w - 1) / w * w; }

// ---------------------------------------------------------------------------------------------
// The filter's Bayes step (the reference is IntentFilter._terms in filter.py)
// ---------------------------------------------------------------------------------------------
template <typename T>
void filter_terms_run(const T* vals, const Geometry& geo, const T* states, const T* goals, const T* gcos,
                      const T* gsin, const double* om,
                      const double* ac, const double* gam, const double* bet, const T* logw, const int64_t* idx,
                      const T* logwc, const T* lp0, T* post, T* pbar, T* ess, int64_t B, int64_t G, int64_t NW,
                      int64_t NA, int64_t NB, int64_t NG, int64_t C, double h, double v_clamp) {
  typedef Vec<T> VT;
  typedef typename VT::V V;
  typedef Vec<double> VD;
  typedef typename VD::V VDv;
  const int64_t U = NW * NA;
  const int64_t Up = round_up(U, 16);       // a whole number of float and double vectors
  const int64_t H = NB * NG, GH = G * H;    // hypotheses per goal, per trajectory
  const int64_t GHp = round_up(GH, VT::W);
  const int64_t Gp = round_up(G, Vec<double>::W);
  const double inf = std::numeric_limits<double>::infinity();
  // per discount: log gamma / h and c = -h / expm1(log gamma) = h / (1 - gamma)
  std::vector<double> lgh(NG), lg(NG), cg(NG);
  std::vector<char> one(NG);
  for (int64_t k = 0; k < NG; ++k) {
    one[k] = gam[k] >= 1.0;
    lg[k] = one[k] ? 0.0 : std::log(gam[k]);
    lgh[k] = lg[k] / h;
    cg[k] = one[k] ? 0.0 : -h / std::expm1(lg[k]);
  }
  parallel_chunks(B, 8, [&](int64_t b0, int64_t b1) {
    SpeedPart sp(NA);
    std::vector<double> nv(NA), nth(NW), ttr(Up), tmin(Gp), fk(NG * Gp);
    std::vector<T> advt(Up), ttrt((size_t)G * Up), ebuf((size_t)GH * Up), z(GHp), lw(GHp), res(GHp), wg(GHp), mx(GHp), wpost(GHp);
    std::vector<T> xo((size_t)C * GHp);
    std::vector<T> lpb(Up, (T)0);  // the habit prior's log p0(u) of the trajectory, zero-padded to Up
    std::vector<double> aobs(C);
    std::vector<typename VT::I> lanes(Up / VT::W);  // per chunk of controls: lane < U
    for (int64_t q = 0; q < Up / VT::W; ++q) {
      typename VT::I l;
      for (int i = 0; i < VT::W; ++i) l[i] = q * VT::W + i < U ? -1 : 0;
      lanes[q] = l;
    }
    const V zero = vset<T>(0);
    for (int64_t b = b0; b < b1; ++b) {
      const T* zb = states + b * 4;
      const double x = zb[0], yy = zb[1], th = zb[2], v = zb[3];
      const double cth = std::cos(th), sth = std::sin(th), hv = h * v;  // once per trajectory
      for (int64_t a = 0; a < NA; ++a) nv[a] = std::min(std::max(v + h * ac[a], 0.0), v_clamp);
      sp.set(geo, nv.data(), NA);  // the speeds do not depend on the goal
      const int64_t* ib = idx + b * C;
      const T* lwc = logwc + b * C;
      if (lp0 != nullptr) std::memcpy(lpb.data(), lp0 + b * U, sizeof(T) * U);
      // 1. per goal: the state in the goal's frame, stepped there (the position update is shared by
      // every control), the successors' TTR, its least value tmin and ttr - tmin
      for (int64_t g = 0; g < G; ++g) {
        const T* gb = goals + (b * G + g) * 3;
        const double cgt = gcos[b * G + g], sgt = gsin[b * G + g];
        const double dx = x - gb[0], dy = yy - gb[1];
        const double cl = cth * cgt + sth * sgt, sl = sth * cgt - cth * sgt;  // cos, sin of th - gth
        const double lx = cgt * dx + sgt * dy + hv * cl, ly = cgt * dy - sgt * dx + hv * sl;
        const double lth = th - (double)gb[2];
        for (int64_t w = 0; w < NW; ++w) nth[w] = lth + h * om[w];
        lookup_successors(vals, geo, lx, ly, nth.data(), sp, NW, NA, ttr.data());
        for (int64_t u = U; u < Up; ++u) ttr[u] = inf;
        VDv mv = vload<double>(&ttr[0]);
        for (int64_t u = VD::W; u < Up; u += VD::W) {
          const VDv t = vload<double>(&ttr[u]);
          mv = t < mv ? t : mv;
        }
        const double tm = hmin<double>(mv);
        tmin[g] = tm;
        T* dt = &ttrt[(size_t)g * Up];
        for (int64_t u = 0; u < U; ++u) dt[u] = (T)(ttr[u] - tm);  // >= 0, 0 at the best control
        for (int64_t u = U; u < Up; ++u) dt[u] = 0;
      }
      // 2. per discount and goal: f = c gamma^(tmin / h + 1), vectorized over the goals
      for (int64_t g = G; g < Gp; ++g) tmin[g] = 0;
      for (int64_t k = 0; k < NG; ++k) {
        if (one[k]) continue;
        for (int64_t g = 0; g < Gp; g += VD::W)
          vstore<double>(&fk[k * Gp + g], cg[k] * vexp<double>((vload<double>(&tmin[g]) / h + 1.0) * lg[k]));
      }
      // 3. per goal and discount the advantages; per optimality exp(beta A), Z and the observed corners
      for (int64_t g = 0; g < G; ++g) {
        const T* dt = &ttrt[(size_t)g * Up];
        for (int64_t k = 0; k < NG; ++k) {
          // advantages A = Q - max Q = f (gamma^((ttr - tmin) / h) - 1)
          if (one[k]) {
            for (int64_t u = 0; u < Up; ++u) advt[u] = -dt[u];
          } else {
            const T f = (T)fk[k * Gp + g];
            const T l = (T)lgh[k];
            for (int64_t u = 0; u < Up; u += VT::W) vstore<T>(&advt[u], f * vexpm1<T>(vload<T>(dt + u) * l));
          }
          for (int64_t c = 0; c < C; ++c) aobs[c] = advt[ib[c]];
          for (int64_t j = 0; j < NB; ++j) {
            const int64_t row = (g * NB + j) * NG + k;  // (goal, beta, gamma), the belief's order
            const double beta = bet[j];
            const T bt = (T)beta;
            T* e = &ebuf[(size_t)row * Up];
            V acc = vset<T>(0);
            for (int64_t u = 0, q = 0; u < Up; u += VT::W, ++q) {
              // p0(u) exp(beta A): beta A + log p0 <= 0, so nothing overflows
              V ev = lp0 != nullptr ? vexp<T>(vload<T>(&advt[u]) * bt + vload<T>(&lpb[u])) : vexp<T>(vload<T>(&advt[u]) * bt);
              ev = lanes[q] ? ev : zero;  // the padding lanes beyond U count as probability 0
              vstore<T>(e + u, ev);
              acc += ev;
            }
            // >= 1 without a prior (the best control contributes exp(0)); with one, >= the best
            // control's p0, which the prior's floor keeps away from 0
            z[row] = hsum<T>(acc);
            // beta A + log p0 + log w at the observed control's corners, and their maximum
            T m = -std::numeric_limits<T>::infinity();
            for (int64_t c = 0; c < C; ++c) {
              const T xc = (T)(beta * aobs[c]) + lwc[c] + (lp0 != nullptr ? lpb[ib[c]] : (T)0);
              xo[c * GHp + row] = xc;
              m = std::max(m, xc);
            }
            mx[row] = m;
          }
        }
      }
      // vectorized over the (goal, beta, gamma) rows: log Z, the log-likelihood, the predictive weights
      const T* lwb = logw + b * GH;
      for (int64_t r = 0; r < GHp; ++r) {
        if (r < GH) {
          lw[r] = lwb[r];
        } else {
          lw[r] = -std::numeric_limits<T>::infinity();
          z[r] = 1;
          mx[r] = 0;
          for (int64_t c = 0; c < C; ++c) xo[c * GHp + r] = 0;
        }
      }
      for (int64_t r = 0; r < GHp; r += VT::W) {
        const V lzv = vlog<T>(vload<T>(&z[r]));
        vstore<T>(&wg[r], vexp<T>(vload<T>(&lw[r]) - lzv));
        if (C == 1) {
          vstore<T>(&res[r], vload<T>(&xo[r]) - lzv);
        } else {  // log sum_c w_c exp(beta A_c) = m + log sum_c exp(x_c - m), the sum >= 1
          const V m = vload<T>(&mx[r]);
          V s = vset<T>(0);
          for (int64_t c = 0; c < C; ++c) s += vexp<T>(vload<T>(&xo[c * GHp + r]) - m);
          vstore<T>(&res[r], m + vlog<T>(s) - lzv);
        }
      }
      // the posterior log w + ll, normalized over (goal, beta, gamma), and the goal marginal's ESS
      V mv = vset<T>(-std::numeric_limits<T>::infinity());
      for (int64_t r = 0; r < GHp; r += VT::W) {
        const V pv = vload<T>(&lw[r]) + vload<T>(&res[r]);  // the padding rows stay -inf
        vstore<T>(&res[r], pv);
        mv = pv > mv ? pv : mv;
      }
      const T mpost = hmax<T>(mv);
      V sv = vset<T>(0);
      for (int64_t r = 0; r < GHp; r += VT::W) sv += vexp<T>(vload<T>(&res[r]) - mpost);
      const T lse = mpost + std::log(hsum<T>(sv));
      T* lb = post + b * GH;
      for (int64_t r = 0; r < GHp; r += VT::W) {
        const V pv = vload<T>(&res[r]) - lse;
        vstore<T>(&res[r], pv);
        vstore<T>(&wpost[r], vexp<T>(pv));
      }
      std::memcpy(lb, res.data(), sizeof(T) * GH);
      double s2 = 0.0;
      for (int64_t g = 0; g < G; ++g) {
        double mg = 0.0;
        for (int64_t q = 0; q < H; ++q) mg += (double)wpost[g * H + q];
        s2 += mg * mg;
      }
      ess[b] = (T)(1.0 / s2);
      // predictive: sum over the rows of w / Z exp(beta A)
      T* pb = pbar + b * U;
      std::vector<V> accs(Up / VT::W, vset<T>(0));
      for (int64_t r = 0; r < GH; ++r) {
        const T wr = wg[r];
        if (wr == 0) continue;
        const T* e = &ebuf[(size_t)r * Up];
        for (int64_t k = 0; k < Up / VT::W; ++k) accs[k] += wr * vload<T>(e + k * VT::W);
      }
      for (int64_t k = 0; k < Up / VT::W; ++k)
        for (int64_t i = 0; i < VT::W && k * VT::W + i < U; ++i) pb[k * VT::W + i] = accs[k][i];
    }
  });
}

// One particle-forecast step per particle p (goal frame): the successors' TTR, A = Q - max Q for its
// discount, w_u = exp(beta A_u + log p0_u), the control u with cdf(u - 1) <= v < cdf(u) for
// v = min(draw * sum w, the float below sum w), then the Euler step under u (plus the jitter).
// The habit prior's row is lp_rows[p] when given, else table[speed bin of the particle, context]
// with context = prev[p] (or the "none" row C - 1 where prev[p] < 0), else none.
template <typename T>
void pf_step_run(const T* vals, const Geometry& geo, const T* z, const double* gam, const double* bet,
                 const double* om, const double* ac, const T* draw, const T* jit, const T* lp_rows,
                 const double* table, const double* edges, int64_t n_edges, int64_t C, const int64_t* prev,
                 T* z_out, int64_t* u_out, int64_t P, int64_t NW, int64_t NA, double h, double v_clamp) {
  const int64_t U = NW * NA;
  const int64_t Up = round_up(U, Vec<double>::W);
  typedef Vec<double> VD;
  typedef typename VD::V VDv;
  parallel_chunks(P, 512, [&](int64_t p0, int64_t p1) {
    SpeedPart sp(NA);
    std::vector<double> nv(NA), nth(NW), ttr(Up), w(Up), cdf(U);
    for (int64_t p = p0; p < p1; ++p) {
      const T* zp = z + p * 4;
      const double x = zp[0], y = zp[1], th = zp[2], v = zp[3];
      const double hv = h * v;
      const double lx = x + hv * std::cos(th), ly = y + hv * std::sin(th);
      for (int64_t a = 0; a < NA; ++a) nv[a] = std::min(std::max(v + h * ac[a], 0.0), v_clamp);
      for (int64_t k = 0; k < NW; ++k) nth[k] = th + h * om[k];
      sp.set(geo, nv.data(), NA);
      lookup_successors(vals, geo, lx, ly, nth.data(), sp, NW, NA, ttr.data());
      double tm = ttr[0];
      for (int64_t u = 1; u < U; ++u) tm = ttr[u] < tm ? ttr[u] : tm;
      const double g = gam[p], beta = bet[p];
      // the habit prior's log p0 row of this particle (or zeros)
      const T* lrow = nullptr;
      const double* trow = nullptr;
      if (lp_rows != nullptr) {
        lrow = lp_rows + p * U;
      } else if (table != nullptr) {
        int64_t s = 0;
        while (s < n_edges && v >= edges[s]) ++s;  // bucketize(right=True)
        const int64_t c = prev[p] < 0 ? C - 1 : (C == 1 ? 0 : prev[p]);
        trow = table + (s * C + c) * U;
      }
      if (g >= 1.0) {
        for (int64_t u = 0; u < U; ++u) w[u] = -(ttr[u] - tm) * beta;
      } else {
        const double lg = std::log(g);
        const double f = (-h / std::expm1(lg)) * std::exp((tm / h + 1.0) * lg);  // c gamma^(K* + 1)
        const double l = lg / h;
        for (int64_t u = 0; u < U; ++u) w[u] = (ttr[u] - tm) * l;
        for (int64_t u = U; u < Up; ++u) w[u] = 0.0;
        for (int64_t u = 0; u < Up; u += VD::W) vstore<double>(&w[u], (f * beta) * vexpm1<double>(vload<double>(&w[u])));
      }
      if (lrow != nullptr) {
        for (int64_t u = 0; u < U; ++u) w[u] += (double)lrow[u];
      } else if (trow != nullptr) {
        for (int64_t u = 0; u < U; ++u) w[u] += trow[u];
      }
      for (int64_t u = U; u < Up; ++u) w[u] = -1e300;
      for (int64_t u = 0; u < Up; u += VD::W) vstore<double>(&w[u], vexp<double>(vload<double>(&w[u])));
      double acc = 0.0;
      for (int64_t u = 0; u < U; ++u) {
        acc += w[u];
        cdf[u] = acc;
      }
      const double vdraw = std::min((double)draw[p] * acc, std::nextafter(acc, 0.0));
      int64_t k = 0;
      while (k < U - 1 && cdf[k] <= vdraw) ++k;
      u_out[p] = k;
      double wk = om[k / NA], ak = ac[k % NA];
      if (jit != nullptr) {
        wk += (double)jit[p * 2];
        ak += (double)jit[p * 2 + 1];
      }
      double nt = th + h * wk;
      nt = nt + M_PI;
      nt -= std::floor(nt / (2.0 * M_PI)) * (2.0 * M_PI);
      nt -= M_PI;
      T* zo = z_out + p * 4;
      zo[0] = (T)lx;
      zo[1] = (T)ly;
      zo[2] = (T)nt;
      zo[3] = (T)std::min(std::max(v + h * ak, 0.0), v_clamp);
    }
  });
}

Geometry geometry_of(const torch::Tensor& vals, double E, double xw, double vmax, double vw, double amax,
                     double r, double target) {
  TORCH_CHECK(vals.dim() == 4 && vals.is_contiguous(), "values must be a contiguous (N, N, J, L) tensor");
  const int64_t N = vals.size(0), J = vals.size(2), L = vals.size(3);
  TORCH_CHECK(vals.size(1) == N && N >= 2 && L >= 2 && J >= 1, "bad table shape");
  return make_geometry(N, J, L, E, xw, vmax, vw, amax, r, target);
}

}  // namespace

torch::Tensor successor_lookup(torch::Tensor vals, torch::Tensor px, torch::Tensor py, torch::Tensor th,
                               torch::Tensor vv, double E, double xw, double vmax, double vw, double amax,
                               double r, double target) {
  const Geometry g = geometry_of(vals, E, xw, vmax, vw, amax, r, target);
  TORCH_CHECK(px.dim() == 1 && py.sizes() == px.sizes() && th.dim() == 2 && vv.dim() == 2 &&
              th.size(0) == px.size(0) && vv.size(0) == px.size(0), "bad shapes");
  TORCH_CHECK(px.is_contiguous() && py.is_contiguous() && th.is_contiguous() && vv.is_contiguous(),
              "inputs must be contiguous");
  TORCH_CHECK(vals.scalar_type() == px.scalar_type() && px.scalar_type() == py.scalar_type() &&
              px.scalar_type() == th.scalar_type() && px.scalar_type() == vv.scalar_type(), "dtypes differ");
  const int64_t P = px.size(0), NW = th.size(1), NA = vv.size(1);
  auto out = torch::empty({P, NW, NA}, px.options());
  AT_DISPATCH_FLOATING_TYPES(px.scalar_type(), "successor_lookup", [&] {
    successor_lookup_run<scalar_t>(vals.data_ptr<scalar_t>(), g, px.data_ptr<scalar_t>(), py.data_ptr<scalar_t>(),
                                   th.data_ptr<scalar_t>(), vv.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(),
                                   P, NW, NA);
  });
  return out;
}

std::vector<torch::Tensor> filter_terms(torch::Tensor vals, torch::Tensor states, torch::Tensor goals,
                                        torch::Tensor goal_cos, torch::Tensor goal_sin,
                                        torch::Tensor omegas, torch::Tensor accels, torch::Tensor gammas,
                                        torch::Tensor betas, torch::Tensor log_w, torch::Tensor idx,
                                        torch::Tensor log_wc, torch::Tensor log_prior, double h, double v_clamp,
                                        double E, double xw, double vmax, double vw, double amax, double r,
                                        double target) {
  const Geometry geo = geometry_of(vals, E, xw, vmax, vw, amax, r, target);
  const auto dt = vals.scalar_type();
  TORCH_CHECK(states.dim() == 2 && states.size(1) == 4, "states must be (B, 4)");
  const int64_t B = states.size(0);
  TORCH_CHECK(goals.dim() == 3 && goals.size(0) == B && goals.size(2) == 3, "goals must be (B, G, 3)");
  const int64_t G = goals.size(1);
  const int64_t NW = omegas.numel(), NA = accels.numel(), NG = gammas.numel(), NB = betas.numel();
  TORCH_CHECK(log_w.dim() == 4 && log_w.size(0) == B && log_w.size(1) == G && log_w.size(2) == NB &&
              log_w.size(3) == NG, "log_w must be (B, G, Nb, Ng)");
  TORCH_CHECK(idx.dim() == 2 && idx.size(0) == B && idx.scalar_type() == torch::kInt64, "idx must be (B, C) int64");
  const int64_t C = idx.size(1);
  TORCH_CHECK(C >= 1 && log_wc.dim() == 2 && log_wc.size(0) == B && log_wc.size(1) == C, "log_wc must be (B, C)");
  TORCH_CHECK(omegas.scalar_type() == torch::kFloat64 && accels.scalar_type() == torch::kFloat64 &&
              gammas.scalar_type() == torch::kFloat64 && betas.scalar_type() == torch::kFloat64,
              "omegas, accels, gammas and betas must be float64");
  TORCH_CHECK(goal_cos.dim() == 2 && goal_cos.size(0) == B && goal_cos.size(1) == G &&
              goal_sin.sizes() == goal_cos.sizes(), "goal_cos and goal_sin must be (B, G)");
  for (const auto* t : {&states, &goals, &goal_cos, &goal_sin, &log_w, &log_wc})
    TORCH_CHECK(t->scalar_type() == dt && t->is_contiguous(), "states, goals, goal_cos, goal_sin, log_w and log_wc "
                "must be contiguous and of the table's dtype");
  TORCH_CHECK(idx.is_contiguous() && omegas.is_contiguous() && accels.is_contiguous() && gammas.is_contiguous() &&
              betas.is_contiguous(), "inputs must be contiguous");
  const int64_t U = NW * NA;
  TORCH_CHECK(NW >= 1 && NA >= 1 && NG >= 1 && NB >= 1 && G >= 1, "empty control set or hypothesis grid");
  TORCH_CHECK(idx.numel() == 0 || (idx.min().item<int64_t>() >= 0 && idx.max().item<int64_t>() < U),
              "control index out of range");
  const bool has_prior = log_prior.numel() > 0;
  TORCH_CHECK(!has_prior || (log_prior.dim() == 2 && log_prior.size(0) == B && log_prior.size(1) == U &&
                             log_prior.scalar_type() == dt && log_prior.is_contiguous()),
              "log_prior must be empty or a contiguous (B, U) tensor of the table's dtype");
  auto post = torch::empty({B, G, NB, NG}, states.options());
  auto pbar = torch::empty({B, U}, states.options());
  auto ess = torch::empty({B}, states.options());
  AT_DISPATCH_FLOATING_TYPES(dt, "filter_terms", [&] {
    filter_terms_run<scalar_t>(vals.data_ptr<scalar_t>(), geo, states.data_ptr<scalar_t>(), goals.data_ptr<scalar_t>(),
                               goal_cos.data_ptr<scalar_t>(), goal_sin.data_ptr<scalar_t>(),
                               omegas.data_ptr<double>(), accels.data_ptr<double>(), gammas.data_ptr<double>(),
                               betas.data_ptr<double>(), log_w.data_ptr<scalar_t>(), idx.data_ptr<int64_t>(),
                               log_wc.data_ptr<scalar_t>(), has_prior ? log_prior.data_ptr<scalar_t>() : nullptr,
                               post.data_ptr<scalar_t>(), pbar.data_ptr<scalar_t>(), ess.data_ptr<scalar_t>(),
                               B, G, NW, NA, NB, NG, C, h, v_clamp);
  });
  return {post, pbar, ess};
}

std::vector<torch::Tensor> pf_step(torch::Tensor vals, torch::Tensor z, torch::Tensor gammas, torch::Tensor betas,
                                   torch::Tensor omegas, torch::Tensor accels, torch::Tensor draws,
                                   torch::Tensor jitter, torch::Tensor lp_rows, torch::Tensor table,
                                   torch::Tensor edges, torch::Tensor prev, double h, double v_clamp, double E,
                                   double xw, double vmax, double vw, double amax, double r, double target) {
  const Geometry geo = geometry_of(vals, E, xw, vmax, vw, amax, r, target);
  const auto dt = vals.scalar_type();
  TORCH_CHECK(z.dim() == 2 && z.size(1) == 4 && z.scalar_type() == dt && z.is_contiguous(),
              "z must be a contiguous (P, 4) tensor of the table's dtype");
  const int64_t P = z.size(0), NW = omegas.numel(), NA = accels.numel(), U = NW * NA;
  TORCH_CHECK(NW >= 1 && NA >= 1, "empty control set");
  for (const auto* t : {&gammas, &betas, &omegas, &accels})
    TORCH_CHECK(t->scalar_type() == torch::kFloat64 && t->is_contiguous(), "gammas, betas, omegas and accels "
                "must be contiguous float64");
  TORCH_CHECK(gammas.numel() == P && betas.numel() == P, "gammas and betas need one value per particle");
  TORCH_CHECK(draws.numel() == P && draws.scalar_type() == dt && draws.is_contiguous(), "draws must be (P,)");
  const bool has_jit = jitter.numel() > 0, has_rows = lp_rows.numel() > 0, has_table = table.numel() > 0;
  TORCH_CHECK(!has_jit || (jitter.dim() == 2 && jitter.size(0) == P && jitter.size(1) == 2 &&
                           jitter.scalar_type() == dt && jitter.is_contiguous()), "jitter must be empty or (P, 2)");
  TORCH_CHECK(!has_rows || (lp_rows.dim() == 2 && lp_rows.size(0) == P && lp_rows.size(1) == U &&
                            lp_rows.scalar_type() == dt && lp_rows.is_contiguous()), "lp_rows must be empty or (P, U)");
  int64_t C = 0;
  if (has_table) {
    TORCH_CHECK(table.dim() == 3 && table.size(2) == U && table.scalar_type() == torch::kFloat64 &&
                table.is_contiguous(), "table must be a contiguous (S, C, U) float64 tensor");
    TORCH_CHECK(edges.dim() == 1 && edges.numel() == table.size(0) - 1 && edges.scalar_type() == torch::kFloat64 &&
                edges.is_contiguous(), "edges must be (S - 1,) float64");
    TORCH_CHECK(prev.numel() == P && prev.scalar_type() == torch::kInt64 && prev.is_contiguous(), "prev must be (P,) int64");
    C = table.size(1);
    TORCH_CHECK(C == 1 || C == U + 1, "the habit table needs 1 or U + 1 contexts");
  }
  auto z_out = torch::empty_like(z);
  auto u_out = torch::empty({P}, z.options().dtype(torch::kInt64));
  AT_DISPATCH_FLOATING_TYPES(dt, "pf_step", [&] {
    pf_step_run<scalar_t>(vals.data_ptr<scalar_t>(), geo, z.data_ptr<scalar_t>(), gammas.data_ptr<double>(),
                          betas.data_ptr<double>(), omegas.data_ptr<double>(), accels.data_ptr<double>(),
                          draws.data_ptr<scalar_t>(), has_jit ? jitter.data_ptr<scalar_t>() : nullptr,
                          has_rows ? lp_rows.data_ptr<scalar_t>() : nullptr,
                          has_table ? table.data_ptr<double>() : nullptr, has_table ? edges.data_ptr<double>() : nullptr,
                          has_table ? edges.numel() : 0, C, has_table ? prev.data_ptr<int64_t>() : nullptr,
                          z_out.data_ptr<scalar_t>(), u_out.data_ptr<int64_t>(), P, NW, NA, h, v_clamp);
  });
  return {z_out, u_out};
}

// The SIMD functions on a tensor, for their tests: which = 0 exp, 1 expm1, 2 log
torch::Tensor simd_math(torch::Tensor x, int64_t which) {
  TORCH_CHECK(x.dim() == 1 && x.is_contiguous() && x.device().is_cpu(), "x must be a contiguous 1-d CPU tensor");
  TORCH_CHECK(which >= 0 && which <= 2, "which must be 0 (exp), 1 (expm1) or 2 (log)");
  auto out = torch::empty_like(x);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "simd_math", [&] {
    typedef Vec<scalar_t> C;
    const int64_t n = x.numel(), W = C::W;
    std::vector<scalar_t> buf(round_up(n, W), (scalar_t)1);
    std::memcpy(buf.data(), x.data_ptr<scalar_t>(), sizeof(scalar_t) * n);
    for (int64_t i = 0; i < (int64_t)buf.size(); i += W) {
      const typename C::V v = vload<scalar_t>(&buf[i]);
      vstore<scalar_t>(&buf[i], which == 0 ? vexp<scalar_t>(v) : which == 1 ? vexpm1<scalar_t>(v) : vlog<scalar_t>(v));
    }
    std::memcpy(out.data_ptr<scalar_t>(), buf.data(), sizeof(scalar_t) * n);
  });
  return out;
}
