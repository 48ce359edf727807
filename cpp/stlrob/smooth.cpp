#include "stlrob/smooth.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>

#include "stlrob/parallel.hpp"
#include "stlrob/pointwise.hpp"

namespace stlrob {
namespace {

constexpr double kNegInf = -std::numeric_limits<double>::infinity();
constexpr double kLn2 = 0.693147180559945309417;

// smax(x, y) and its weight d smax / d x (the other operand's is 1 - wx).  Infinite
// operands give the exact limit (smax(inf, y) = inf, smax(-inf, y) = y), never NaN.
inline double smax2(double x, double y, double beta, double& wx) {
  if (x == y) {
    wx = 0.5;
    return x + kLn2 / beta;
  }
  const bool left = x > y;
  const double e = std::exp(-beta * (left ? x - y : y - x));  // in [0, 1)
  wx = left ? 1.0 / (1.0 + e) : e / (1.0 + e);
  return (left ? x : y) + std::log1p(e) / beta;
}
inline double smin2(double x, double y, double beta, double& wx) { return -smax2(-x, -y, beta, wx); }

// A sum of weighted exponentials, sum_j w_j exp(beta (k_j - m)), kept as (m, s) with m
// the largest key (every term is at most |w_j|: nothing overflows).  Adding a pair
// rescales the smaller one; equal maxima (also both infinite) just add.
inline void add_pair(double& m, double& s, double m2, double s2, double beta) {
  if (m2 > m) {
    std::swap(m, m2);
    std::swap(s, s2);
  }
  if (m2 == m) s += s2;
  else s += s2 * std::exp(beta * (m2 - m));  // m2 < m: a factor in [0, 1)
}

// For i in [0, n): the pair of the window [i+a, min(i+b, n-1)] (b == kInf: up to n-1) of
// the terms (key[j], wt[j]); an empty window (i+a > n-1) gives (-inf, 0).  Blocks of the
// window's width W: g runs from each block's start, h towards its end, and a window is
// h at its first element, with g at its last when that lies in the next block (van Herk
// 1992; Gil and Werman 1993): O(1) per element whatever W is, and the two parts are
// disjoint, so no term is ever removed from a sum.
void sliding_pairs(const double* key, const double* wt, int64_t n, int64_t a, int64_t b, double beta, double* om,
                   double* os, std::vector<double>& gm, std::vector<double>& gs, std::vector<double>& hm,
                   std::vector<double>& hs) {
  const int64_t W = b == kInf ? n : std::max<int64_t>(1, std::min<int64_t>(b - a + 1, n));
  gm.resize(n);
  gs.resize(n);
  hm.resize(n);
  hs.resize(n);
  for (int64_t blk = 0; blk < n; blk += W) {
    const int64_t end = std::min(blk + W, n);
    gm[blk] = key[blk];
    gs[blk] = wt[blk];
    for (int64_t j = blk + 1; j < end; ++j) {
      gm[j] = gm[j - 1];
      gs[j] = gs[j - 1];
      add_pair(gm[j], gs[j], key[j], wt[j], beta);
    }
    hm[end - 1] = key[end - 1];
    hs[end - 1] = wt[end - 1];
    for (int64_t j = end - 2; j >= blk; --j) {
      hm[j] = hm[j + 1];
      hs[j] = hs[j + 1];
      add_pair(hm[j], hs[j], key[j], wt[j], beta);
    }
  }
  for (int64_t i = 0; i < n; ++i) {
    const int64_t lo = i + a;
    if (lo > n - 1) {
      om[i] = kNegInf;
      os[i] = 0.0;
      continue;
    }
    const int64_t hi = b == kInf ? n - 1 : std::min(i + b, n - 1);
    om[i] = hm[lo];
    os[i] = hs[lo];
    if (lo / W != hi / W) add_pair(om[i], os[i], gm[hi], gs[hi], beta);
  }
}

// ---- Bounded until p U[0,w] q: u at r is the recursion u_j = smin(p_j, smax(q_j, u_{j+1}))
// on the window [r, hi], hi = min(r + w, n-1), started with u_{hi+1} = -inf.  In exp space,
// P = exp(-beta p), Q = exp(-beta q), U = exp(-beta u), a step is the Moebius map
// U_j = ((P+Q) U_{j+1} + P Q) / (U_{j+1} + Q) of the matrix [[P+Q, PQ], [1, Q]], and u at r is
// the product of the window's matrices applied to U = inf, the vector (1, 0).  Maps do not
// change when a matrix is scaled, and all entries are >= 0, so an entry E is kept as
// -log(E) / beta ("value units"; +inf is a zero entry) up to a common shift: the product is
// (AB)_ik = smin(A_i0 + B_0k, A_i1 + B_1k), a stable log-sum-exp, and it is shifted to a
// smallest entry of 0 so that nothing grows with the window.  The products slide in blocks
// of the window's width as sliding_pairs does (the product is associative, not
// commutative: the block's part from r on, times the next block's part up to hi).

constexpr double kPosInf = std::numeric_limits<double>::infinity();

// The step's matrix; infinite operands are the limits of the map: p = -inf gives the
// constant u = -inf, q = +inf the constant u = p, q = -inf the map smin(p, u_next), and
// p = +inf (the general form, where P = 0) the map smax(q, u_next).
inline SoftMat step(double p, double q, double beta) {
  double w;
  if (p == kNegInf) return {0.0, 0.0, kPosInf, kPosInf};
  if (q == kPosInf) return {p, p, 0.0, 0.0};
  if (q == kNegInf) return {0.0, p, kPosInf, 0.0};
  return {smin2(p, q, beta, w), p + q, 0.0, q};
}

// gp, gq += the adjoint bar of step(p, q)'s finite entries carried to p and q.
inline void step_vjp(double p, double q, double beta, const SoftMat& bar, double& gp, double& gq) {
  if (p == kNegInf) return;
  if (q == kPosInf) {
    gp += bar[0] + bar[1];
  } else if (q == kNegInf) {
    gp += bar[1];
  } else {
    double w;
    smin2(p, q, beta, w);
    gp += bar[0] * w + bar[1];
    gq += bar[0] * (1.0 - w) + bar[1] + bar[3];
  }
}

// A B, shifted to a smallest entry of 0 (no entry of a step or product is -inf, and a
// column of them is never all +inf: at least one entry is finite).
inline SoftMat mul(const SoftMat& A, const SoftMat& B, double beta) {
  double w;
  SoftMat C = {smin2(A[0] + B[0], A[1] + B[2], beta, w), smin2(A[0] + B[1], A[1] + B[3], beta, w),
               smin2(A[2] + B[0], A[3] + B[2], beta, w), smin2(A[2] + B[1], A[3] + B[3], beta, w)};
  const double m = std::min({C[0], C[1], C[2], C[3]});
  for (double& c : C) c -= m;
  return C;
}

// Abar, Bbar += the adjoints of A and B from Cbar, the adjoint of C = A B.  The shift is
// left out: the output moves with a common shift of any product's entries, so every
// adjoint sums to 0 and the shift's own adjoint vanishes.  An infinite entry of C has no
// adjoint (nothing moves it).
inline void mul_vjp(const SoftMat& A, const SoftMat& B, const SoftMat& Cbar, double beta, SoftMat& Abar,
                    SoftMat& Bbar) {
  for (int i = 0; i < 2; ++i)
    for (int k = 0; k < 2; ++k) {
      const double c = Cbar[2 * i + k];
      double w;
      if (c == 0.0 || !std::isfinite(smin2(A[2 * i] + B[k], A[2 * i + 1] + B[2 + k], beta, w))) continue;
      Abar[2 * i] += c * w;
      Abar[2 * i + 1] += c * (1.0 - w);
      Bbar[k] += c * w;
      Bbar[2 + k] += c * (1.0 - w);
    }
}

// The window [r, hi]'s product applied to U = inf, (c0, c1) = suf[r] z with z the first
// column of pre[hi] when hi lies in the next block, (0, +inf) (the vector (1, 0)) when
// not; u = c0 - c1.  w0, w1: the softmax weights of c0 and c1 on their first terms.
struct Window {
  double z0, z1, c0, c1, w0, w1;
  Window(const SoftMat& suf, const SoftMat* pre, double beta)
      : z0(pre ? (*pre)[0] : 0.0), z1(pre ? (*pre)[2] : kPosInf) {
    c0 = smin2(suf[0] + z0, suf[1] + z1, beta, w0);
    c1 = smin2(suf[2] + z0, suf[3] + z1, beta, w1);
  }
};

// v[at(r)] = u at r for r in [0, n) with at(r) = r (until) or n-1-r (since: the until of
// the reversed range).  pre, suf: the block products, kept for bounded_until_vjp.
void bounded_until(const double* x, const double* y, int64_t n, int64_t w, bool reversed, double beta,
                   std::vector<SoftMat>& steps, std::vector<SoftMat>& pre, std::vector<SoftMat>& suf, double* v) {
  auto at = [&](int64_t r) { return reversed ? n - 1 - r : r; };
  const int64_t W = std::min(w, n - 1) + 1;
  steps.resize(n);
  pre.resize(n);
  suf.resize(n);
  for (int64_t r = 0; r < n; ++r) steps[r] = step(x[at(r)], y[at(r)], beta);
  for (int64_t blk = 0; blk < n; blk += W) {
    const int64_t end = std::min(blk + W, n);
    pre[blk] = steps[blk];
    for (int64_t r = blk + 1; r < end; ++r) pre[r] = mul(pre[r - 1], steps[r], beta);
    suf[end - 1] = steps[end - 1];
    for (int64_t r = end - 2; r >= blk; --r) suf[r] = mul(steps[r], suf[r + 1], beta);
  }
  for (int64_t r = 0; r < n; ++r) {
    const int64_t hi = std::min(r + w, n - 1);
    const Window win(suf[r], r / W != hi / W ? &pre[hi] : nullptr, beta);
    v[at(r)] = win.c0 - win.c1;  // +-inf when c0 or c1 is (never both)
  }
}

// gx, gy += sum_r g[at(r)] d v[at(r)] / d (x, y), back through the products of
// bounded_until (pre, suf, v as it left them).  An infinite output has gradient 0.
void bounded_until_vjp(const double* x, const double* y, int64_t n, int64_t w, bool reversed, double beta,
                       const std::vector<SoftMat>& pre, const std::vector<SoftMat>& suf, const double* v,
                       const double* g, double* gx, double* gy, std::vector<SoftMat>& steps,
                       std::vector<SoftMat>& pre_bar, std::vector<SoftMat>& suf_bar) {
  auto at = [&](int64_t r) { return reversed ? n - 1 - r : r; };
  const int64_t W = std::min(w, n - 1) + 1;
  steps.resize(n);
  for (int64_t r = 0; r < n; ++r) steps[r] = step(x[at(r)], y[at(r)], beta);
  pre_bar.assign(n, SoftMat{});
  suf_bar.assign(n, SoftMat{});
  for (int64_t r = 0; r < n; ++r) {
    const double gr = g[at(r)];
    if (gr == 0.0 || !std::isfinite(v[at(r)])) continue;
    const int64_t hi = std::min(r + w, n - 1);
    const bool split = r / W != hi / W;
    const Window win(suf[r], split ? &pre[hi] : nullptr, beta);
    // d u = d c0 - d c1
    SoftMat& sb = suf_bar[r];
    sb[0] += gr * win.w0;
    sb[1] += gr * (1.0 - win.w0);
    sb[2] -= gr * win.w1;
    sb[3] -= gr * (1.0 - win.w1);
    if (split) {
      pre_bar[hi][0] += gr * (win.w0 - win.w1);
      pre_bar[hi][2] += gr * (win.w1 - win.w0);
    }
  }
  for (int64_t blk = 0; blk < n; blk += W) {
    const int64_t end = std::min(blk + W, n);
    // suf[r] = steps[r] suf[r+1]: from the block's start, where each adjoint is complete.
    for (int64_t r = blk; r < end; ++r) {
      SoftMat bar{};
      if (r + 1 < end) mul_vjp(steps[r], suf[r + 1], suf_bar[r], beta, bar, suf_bar[r + 1]);
      else bar = suf_bar[r];
      step_vjp(x[at(r)], y[at(r)], beta, bar, gx[at(r)], gy[at(r)]);
    }
    // pre[r] = pre[r-1] steps[r]: from the block's end.
    for (int64_t r = end - 1; r >= blk; --r) {
      SoftMat bar{};
      if (r > blk) mul_vjp(pre[r - 1], steps[r], pre_bar[r], beta, pre_bar[r - 1], bar);
      else bar = pre_bar[r];
      step_vjp(x[at(r)], y[at(r)], beta, bar, gx[at(r)], gy[at(r)]);
    }
  }
}

}  // namespace

Smooth::Smooth(std::shared_ptr<const Program> program) : prog_(std::move(program)), beta_(prog_->options.beta) {
  if (!(beta_ > 0.0) || !std::isfinite(beta_))
    throw std::invalid_argument("the smooth semantics needs a finite temperature beta > 0");
  const size_t n = prog_->nodes.size();
  val_.resize(n);
  grad_.resize(n);
  wa_.resize(n);
  wb_.resize(n);
  pre_.resize(n);
  suf_.resize(n);
}

void Smooth::forward(const Trace& trace, bool check_nan) {
  const Program& prog = *prog_;
  const int32_t n = static_cast<int32_t>(prog.nodes.size());
  const int64_t T = trace.rows;
  P_ = prog.pad_front;
  M_ = P_ + T + prog.pad_back;
  const int64_t M = M_, P = P_;
  const double beta = beta_;
  const bool pad = prog.options.boundary == Boundary::Pad;
  auto row = [&](int64_t i) { return std::clamp<int64_t>(i - P, 0, T - 1); };
  key_.resize(M);
  wt_.assign(M, 1.0);
  m_.resize(M);
  s_.resize(M);
  for (int32_t k = 0; k < n; ++k) {
    const Node& nd = prog.nodes[k];
    std::vector<double>& v = val_[k];
    v.resize(M);
    const double* x = nd.lhs >= 0 ? val_[nd.lhs].data() : nullptr;
    const double* y = nd.rhs >= 0 ? val_[nd.rhs].data() : nullptr;
    if (pointwise_forward(nd, trace, P, M, x, y, v.data())) {
      if (nd.op == Op::Signal || nd.op == Op::Add || nd.op == Op::Sub || nd.op == Op::Mul || nd.op == Op::Div) {
        for (int64_t i = 0; i < M; ++i)
          if (std::isnan(v[i])) {
            if (check_nan) throw NanError(k, row(i));
            v[i] = 0.0;  // nan="propagate": the caller masks what reads it (Options::check_nan)
          }
      }
      continue;
    }
    double w;
    switch (nd.op) {
      case Op::Min: for (int64_t i = 0; i < M; ++i) v[i] = smin2(x[i], y[i], beta, w); break;
      case Op::Max: for (int64_t i = 0; i < M; ++i) v[i] = smax2(x[i], y[i], beta, w); break;
      case Op::Future:
      case Op::Past: {
        // A past window is a future one on the reversed range.
        const bool future = nd.op == Op::Future;
        const double sign = nd.agg == Agg::Max ? 1.0 : -1.0;
        for (int64_t i = 0; i < M; ++i) key_[i] = sign * x[future ? i : M - 1 - i];
        sliding_pairs(key_.data(), wt_.data(), M, nd.lo, nd.hi, beta, m_.data(), s_.data(), gm_, gs_, hm_, hs_);
        const double edge = future ? x[M - 1] : x[0];
        for (int64_t r = 0; r < M; ++r) {
          const int64_t i = future ? r : M - 1 - r;
          if (r + nd.lo > M - 1) v[i] = pad ? edge : nd.value;  // empty
          else v[i] = sign * (std::isfinite(m_[r]) ? m_[r] + std::log(s_[r]) / beta : m_[r]);
        }
        break;
      }
      case Op::UntilInf:
      case Op::SinceInf: {
        // u = smin(p[j], smax(q[j], u_next)), from the window's far end, where u_next = -inf.
        const bool until = nd.op == Op::UntilInf;
        if (nd.hi == kInf) {
          std::vector<double>& wa = wa_[k];
          std::vector<double>& wb = wb_[k];
          wa.resize(M);
          wb.resize(M);
          double u = kNegInf;
          for (int64_t s = 0; s < M; ++s) {
            const int64_t j = until ? M - 1 - s : s;
            u = smin2(x[j], smax2(y[j], u, beta, wb[j]), beta, wa[j]);
            v[j] = u;
          }
        } else {
          bounded_until(x, y, M, nd.hi, !until, beta, steps_, pre_[k], suf_[k], v.data());
        }
        break;
      }
      default: break;  // the leaves and the arithmetic: pointwise_forward
    }
  }
}

void Smooth::backward(const Trace& trace, double* out) {
  const Program& prog = *prog_;
  const int32_t n = static_cast<int32_t>(prog.nodes.size());
  const int64_t M = M_, P = P_;
  const double beta = beta_;
  const bool pad = prog.options.boundary == Boundary::Pad;
  for (int32_t k = n - 1; k >= 0; --k) {
    const Node& nd = prog.nodes[k];
    const double* g = grad_[k].data();
    const double* v = val_[k].data();
    const double* x = nd.lhs >= 0 ? val_[nd.lhs].data() : nullptr;
    const double* y = nd.rhs >= 0 ? val_[nd.rhs].data() : nullptr;
    double* gx = nd.lhs >= 0 ? grad_[nd.lhs].data() : nullptr;
    double* gy = nd.rhs >= 0 ? grad_[nd.rhs].data() : nullptr;
    if (pointwise_backward(nd, trace, P, M, g, x, y, gx, gy, out)) continue;
    double w;
    switch (nd.op) {
      case Op::Min:
      case Op::Max:
        for (int64_t i = 0; i < M; ++i) {
          if (g[i] == 0.0) continue;
          if (nd.op == Op::Min) smin2(x[i], y[i], beta, w);
          else smax2(x[i], y[i], beta, w);
          gx[i] += g[i] * w;
          gy[i] += g[i] * (1.0 - w);
        }
        break;
      case Op::Future:
      case Op::Past: {
        // d V_i / d x_j = exp(beta (s x_j - s V_i)) (s = +1 for max, -1 for min), for j in
        // the window of i; so gx[j] = sum over the outputs i whose window holds j, a
        // sliding sum over the transposed window (past for a future window), of the
        // terms (key -s V_i, weight g_i), times exp(beta s x_j).
        const bool future = nd.op == Op::Future;
        const double sign = nd.agg == Agg::Max ? 1.0 : -1.0;
        // Empty windows: with pad the edge value, gradient 1 (clip: a constant).
        for (int64_t i = 0; i < M; ++i) {
          const bool empty = future ? i + nd.lo > M - 1 : i - nd.lo < 0;
          if (empty) {
            if (pad && g[i] != 0.0) gx[future ? M - 1 : 0] += g[i];
            key_[i] = kNegInf;
            wt_[i] = 0.0;
          } else if (g[i] == 0.0 || !std::isfinite(v[i])) {
            key_[i] = kNegInf;
            wt_[i] = 0.0;
          } else {
            key_[i] = -sign * v[i];
            wt_[i] = g[i];
          }
        }
        // Transposed windows: future window [i+a, i+b] -> outputs [j-b, j-a], a future
        // window on the reversed range; a past window -> [j+a, j+b] directly.
        if (future) {
          std::reverse(key_.begin(), key_.begin() + M);
          std::reverse(wt_.begin(), wt_.begin() + M);
        }
        sliding_pairs(key_.data(), wt_.data(), M, nd.lo, nd.hi, beta, m_.data(), s_.data(), gm_, gs_, hm_, hs_);
        for (int64_t r = 0; r < M; ++r) {
          const int64_t j = future ? M - 1 - r : r;
          if (m_[r] == kNegInf || s_[r] == 0.0 || !std::isfinite(x[j])) continue;
          gx[j] += std::exp(beta * (sign * x[j] + m_[r])) * s_[r];
        }
        break;
      }
      case Op::UntilInf:
      case Op::SinceInf: {
        // u_j = smin(p_j, Y_j), Y_j = smax(q_j, u_next): d u_j = a dp + (1-a) dY,
        // dY = b dq + (1-b) du_next; the gradient runs from the output to the far end.
        const bool until = nd.op == Op::UntilInf;
        if (nd.hi == kInf) {
          const double* wa = wa_[k].data();
          const double* wb = wb_[k].data();
          double carried = 0.0;
          for (int64_t s = 0; s < M; ++s) {
            const int64_t j = until ? s : M - 1 - s;
            const double gu = std::isfinite(v[j]) ? g[j] + carried : 0.0;  // an infinite u has gradient 0
            gx[j] += gu * wa[j];
            const double gY = gu * (1.0 - wa[j]);
            gy[j] += gY * wb[j];
            carried = gY * (1.0 - wb[j]);
          }
        } else {
          bounded_until_vjp(x, y, M, nd.hi, !until, beta, pre_[k], suf_[k], v, g, gx, gy, steps_, pre_bar_,
                            suf_bar_);
        }
        break;
      }
      default: break;  // the leaves and the arithmetic: pointwise_backward
    }
  }
}

double Smooth::robustness(const Trace& trace) {
  forward(trace, prog_->options.check_nan);
  return val_.back()[P_];
}

void Smooth::robustness_vjp(const Trace& trace, double g0, double* out) {
  forward(trace, true);
  for (auto& gr : grad_) gr.assign(M_, 0.0);
  grad_.back()[P_] = g0;
  backward(trace, out);
}

void Smooth::run(Output what, const Trace& trace, double* out) {
  if (trace.rows <= 0) throw std::invalid_argument("empty trajectory");
  const Program& prog = *prog_;
  const int64_t T = trace.rows;
  if (what == Output::Signal || (what == Output::Suffix && !prog.has_past)) {
    forward(trace, prog.options.check_nan);
    std::copy_n(val_.back().data() + P_, T, out);
    return;
  }
  forward(trace, prog.options.check_nan);  // a NaN anywhere is reported as for signal
  if (what == Output::Suffix) {  // suffix[t] = rho(phi, 0) on s_t..s_{T-1}: one pass per t
    for (int64_t t = 0; t < T; ++t) out[t] = robustness(Trace{trace.data + t * trace.cols, T - t, trace.cols});
    return;
  }
  if (!prog.has_future) {  // prefix[t] = rho(phi, 0) on s_0 alone
    std::fill_n(out, T, robustness(Trace{trace.data, 1, trace.cols}));
    return;
  }
  // prefix[t] = rho(phi, 0) on s_0..s_t; from the root's horizon h on it reads s_0..s_h only.
  const int64_t h = prog.horizon[prog.root()];
  const int64_t restarts = std::min(h, T);
  for (int64_t t = 0; t < restarts; ++t) out[t] = robustness(Trace{trace.data, t + 1, trace.cols});
  if (restarts < T) std::fill_n(out + restarts, T - restarts, robustness(Trace{trace.data, restarts + 1, trace.cols}));
}

void Smooth::vjp(Output what, const Trace& trace, const double* g, double* out) {
  if (trace.rows <= 0) throw std::invalid_argument("empty trajectory");
  const int64_t T = trace.rows;
  for (int64_t t = 0; t < T; ++t)
    if (!std::isfinite(g[t]))
      throw std::invalid_argument("grad_output must be finite, got " + std::to_string(g[t]) + " at index " +
                                  std::to_string(t));
  const Program& prog = *prog_;
  forward(trace, true);  // a NaN anywhere is an error
  if (what == Output::Signal || (what == Output::Suffix && !prog.has_past)) {
    for (auto& gr : grad_) gr.assign(M_, 0.0);
    std::copy_n(g, T, grad_.back().data() + P_);
    backward(trace, out);
    return;
  }
  if (what == Output::Suffix) {
    for (int64_t t = 0; t < T; ++t)
      if (g[t] != 0.0) robustness_vjp(Trace{trace.data + t * trace.cols, T - t, trace.cols}, g[t], out + t * trace.cols);
    return;
  }
  if (!prog.has_future) {
    double total = 0.0;
    for (int64_t t = 0; t < T; ++t) total += g[t];
    if (total != 0.0) robustness_vjp(Trace{trace.data, 1, trace.cols}, total, out);
    return;
  }
  const int64_t h = prog.horizon[prog.root()];
  const int64_t restarts = std::min(h, T);
  for (int64_t t = 0; t < restarts; ++t)
    if (g[t] != 0.0) robustness_vjp(Trace{trace.data, t + 1, trace.cols}, g[t], out);
  double total = 0.0;
  for (int64_t t = restarts; t < T; ++t) total += g[t];
  if (total != 0.0) robustness_vjp(Trace{trace.data, restarts + 1, trace.cols}, total, out);
}

void smooth_run_batch(std::shared_ptr<const Program> program, Output what, const Trace& rows,
                      const std::vector<int64_t>& lengths, int threads, double* out) {
  detail::check_lengths(rows, lengths);
  auto each = [&](int64_t e0, int64_t e1, const std::vector<int64_t>& start, const std::atomic<bool>& cancel) {
    Smooth sm(program);
    for (int64_t e = e0; e < e1 && !cancel; ++e) {
      try {
        sm.run(what, Trace{rows.data + start[e] * rows.cols, lengths[e], rows.cols}, out + start[e]);
      } catch (const NanError& err) {
        throw NanError(err.node, err.index + start[e]);
      }
    }
  };
  detail::parallel_episodes(lengths, threads, each);
}

void smooth_robustness_batch(std::shared_ptr<const Program> program, const Trace& rows,
                             const std::vector<int64_t>& lengths, int threads, double* out) {
  detail::check_lengths(rows, lengths);
  auto each = [&](int64_t e0, int64_t e1, const std::vector<int64_t>& start, const std::atomic<bool>& cancel) {
    Smooth sm(program);
    std::vector<double> sig;
    for (int64_t e = e0; e < e1 && !cancel; ++e) {
      sig.resize(lengths[e]);
      try {
        sm.run(Output::Signal, Trace{rows.data + start[e] * rows.cols, lengths[e], rows.cols}, sig.data());
      } catch (const NanError& err) {
        throw NanError(err.node, err.index + start[e]);
      }
      out[e] = sig[0];
    }
  };
  detail::parallel_episodes(lengths, threads, each);
}

void smooth_vjp_batch(std::shared_ptr<const Program> program, Output what, const Trace& rows,
                      const std::vector<int64_t>& lengths, int threads, const double* g, double* out) {
  detail::check_lengths(rows, lengths);
  auto each = [&](int64_t e0, int64_t e1, const std::vector<int64_t>& start, const std::atomic<bool>& cancel) {
    Smooth sm(program);
    for (int64_t e = e0; e < e1 && !cancel; ++e) {
      try {
        sm.vjp(what, Trace{rows.data + start[e] * rows.cols, lengths[e], rows.cols}, g + start[e],
               out + start[e] * rows.cols);
      } catch (const NanError& err) {
        throw NanError(err.node, err.index + start[e]);
      }
    }
  };
  detail::parallel_episodes(lengths, threads, each);
}

}  // namespace stlrob
