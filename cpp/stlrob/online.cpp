#include "stlrob/online.hpp"

#include <algorithm>
#include <cmath>
#include <string>

#include "stlrob/trace.hpp"

namespace stlrob {
namespace {

inline bool unbounded_future(const Node& nd) {
  return (nd.op == Op::Future && nd.hi == kInf) || nd.op == Op::UntilInf;
}
inline bool is_recursion(const Node& nd) {
  return (nd.op == Op::Past && nd.hi == kInf) || nd.op == Op::SinceInf;
}
inline int64_t clamp0(int64_t x) { return x < 0 ? 0 : x; }

}  // namespace

void OnlineMonitor::Buf::cover(int64_t lo, int64_t hi) {
  if (hi < lo) return;
  if (size() == 0) {
    base = lo;
    off = 0;
    v.assign(hi - lo + 1, 0.0);
    return;
  }
  if (lo < base)
    throw std::logic_error("stlrob: online buffer lost position " + std::to_string(lo) + " (it starts at " +
                           std::to_string(base) + ")");
  if (hi >= end()) v.resize(off + (hi - base + 1), 0.0);
}

void OnlineMonitor::Buf::trim_before(int64_t pos) {
  if (pos <= base) return;
  const int64_t drop = std::min(pos - base, size());
  off += drop;
  base += drop;
  if (off > 64 && off > size()) {  // compact: amortized O(1) per position
    v.erase(v.begin(), v.begin() + off);
    off = 0;
  }
}

OnlineMonitor::OnlineMonitor(std::shared_ptr<const Program> program, Anchor anchor)
    : prog_(std::move(program)), anchor_(anchor) {
  const Program& prog = *prog_;
  const int32_t n = static_cast<int32_t>(prog.nodes.size());
  P_ = prog.pad_front;
  E_ = prog.pad_back;
  // Demand, parents before children: which positions each node must provide.
  L_.assign(n, kUnbounded);
  U_.assign(n, -1);
  r_.assign(n, -kUnbounded);
  recursion_.assign(n, 0);
  L_[n - 1] = U_[n - 1] = P_;
  r_[n - 1] = 0;
  for (int32_t k = n - 1; k >= 0; --k) {
    const Node& nd = prog.nodes[k];
    recursion_[k] = is_recursion(nd);
    if (recursion_[k]) L_[k] = 0;  // a recursion resumes from its previous position
    const int64_t L = L_[k], U = U_[k], r = r_[k];
    auto need = [&](int32_t c, int64_t lo, int64_t hi, int64_t rr) {
      if (c < 0) return;
      L_[c] = std::min(L_[c], clamp0(lo));
      U_[c] = std::max(U_[c], hi);
      r_[c] = std::max(r_[c], rr);
    };
    const int64_t b = nd.hi == kInf ? kUnbounded : nd.hi;
    const bool pad = prog.options.boundary == Boundary::Pad;
    switch (nd.op) {
      case Op::Signal: case Op::Const: break;
      case Op::Future:  // with padding, a window past the newest sample reads its value
        need(nd.lhs, pad ? L : sat_add(L, nd.lo), sat_add(U, b), pad ? r : sat_sub(r, nd.lo));
        break;
      case Op::Past:  // with padding, a window before the first sample reads its value
        need(nd.lhs, b >= kUnbounded ? 0 : L - b,
             pad ? std::max<int64_t>(sat_sub(U, nd.lo), 0) : sat_sub(U, nd.lo), sat_add(r, b));
        break;
      case Op::UntilInf:
        need(nd.lhs, L, kUnbounded, r);
        need(nd.rhs, L, kUnbounded, r);
        break;
      case Op::SinceInf:
        need(nd.lhs, 0, U, kUnbounded);
        need(nd.rhs, 0, U, kUnbounded);
        break;
      default:
        need(nd.lhs, L, U, r);
        need(nd.rhs, L, U, r);
    }
  }
  expression_.assign(n, 0);  // arithmetic over signals: pointwise in the current sample
  for (int32_t k = 0; k < n; ++k) {
    const Node& nd = prog.nodes[k];
    const bool arith = nd.op == Op::Signal || nd.op == Op::Const || nd.op == Op::Add || nd.op == Op::Sub ||
                       nd.op == Op::Mul || nd.op == Op::Div || nd.op == Op::Neg || nd.op == Op::Abs;
    expression_[k] = arith && (nd.lhs < 0 || expression_[nd.lhs]) && (nd.rhs < 0 || expression_[nd.rhs]);
  }
  for (int32_t k = 0; k < n; ++k)
    if (expression_[k] && prog.options.check_nan) checked_.push_back(k);
  checked_value_.assign(n, 0.0);
  mode_.assign(n, Mode::Finite);
  for (int32_t k = 0; k < n; ++k) {
    // Future windows asked for a fixed set of positions keep running aggregates; other
    // nodes of unbounded horizon recompute the positions asked for.
    const Node& nd = prog.nodes[k];
    const bool bounded_demand = anchor_ == Anchor::Start && U_[k] < kUnbounded;
    if (bounded_demand && (nd.op == Op::Future || nd.op == Op::UntilInf)) mode_[k] = Mode::Acc;
    else if (prog.horizon[k] >= kUnbounded) mode_[k] = Mode::Range;
  }
  buf_.resize(n);
  acc_.resize(n);
  lo_.assign(n, 0);
  hi_.assign(n, -1);
  sample_.assign(prog.n_columns, 0.0);
  reset();
}

void OnlineMonitor::reset() {
  const int32_t n = static_cast<int32_t>(prog_->nodes.size());
  for (int32_t k = 0; k < n; ++k) {
    buf_[k] = Buf{};
    acc_[k] = Acc{};  // grown with the positions reached (see compute_acc)
  }
  t_ = R_ = -1;
  n_real_ = 0;
  work_ = 0;
  broken_ = false;
}

int64_t OnlineMonitor::memory() const {
  int64_t total = 0;
  for (const Buf& b : buf_) total += static_cast<int64_t>(b.v.capacity());
  for (const Acc& a : acc_) total += static_cast<int64_t>(a.best.capacity() + a.pmin.capacity());
  return total;
}

int64_t OnlineMonitor::settled(int32_t k) const {
  const Node& nd = prog_->nodes[k];
  if (mode_[k] == Mode::Finite) return t_ - prog_->horizon[k];
  if (mode_[k] == Mode::Acc && nd.op == Op::Future && nd.hi != kInf)  // windows folded up to `consumed`
    return std::min(U_[k], acc_[k].consumed - nd.hi);
  return -1;
}

void OnlineMonitor::range(int32_t k, int64_t t, int64_t& lo, int64_t& hi) const {
  const int64_t R = t + E_;
  const bool start = anchor_ == Anchor::Start;
  hi = start ? std::min(R, U_[k]) : R;
  if (expression_[k]) {  // predicates see every sample, so that a NaN anywhere is reported
    lo = t;
    hi = R;
    return;
  }
  switch (mode_[k]) {
    case Mode::Finite:
      lo = clamp0(t - prog_->horizon[k]);
      if (start) lo = std::max(lo, L_[k]);
      break;
    case Mode::Acc: lo = L_[k]; break;
    case Mode::Range:
      if (recursion_[k] || start) lo = L_[k];
      else lo = r_[k] >= kUnbounded ? 0 : clamp0(t - r_[k]);
      break;
  }
}

double OnlineMonitor::push(const double* sample, int64_t row) {
  if (broken_)
    throw std::logic_error("stlrob: the online monitor failed in an earlier push and is unusable; call reset()");
  std::copy_n(sample, prog_->n_columns, sample_.begin());
  check_nan(row);  // the strong guarantee for NaN errors: nothing has changed yet
  try {
    if (n_real_ == 0)
      for (int64_t i = 0; i < P_; ++i) step(row);  // the padded past: copies of s_0
    step(row);
  } catch (...) {
    broken_ = true;  // a half-done step: refuse to go on from it
    throw;
  }
  ++n_real_;
  const int32_t root = prog_->root();
  const int64_t pos = anchor_ == Anchor::Start ? P_ : t_;
  return buf_[root].at(pos);
}

// The expression nodes are pointwise in the current sample (see range()), so their
// values here are the ones step() computes at every position it writes.
void OnlineMonitor::check_nan(int64_t row) {
  const Program& prog = *prog_;
  double* v = checked_value_.data();
  for (int32_t k : checked_) {
    const Node& nd = prog.nodes[k];
    const double x = nd.lhs >= 0 ? v[nd.lhs] : 0.0, y = nd.rhs >= 0 ? v[nd.rhs] : 0.0;
    switch (nd.op) {
      case Op::Signal: v[k] = sample_[nd.column]; break;
      case Op::Const: v[k] = nd.value; break;
      case Op::Add: v[k] = x + y; break;
      case Op::Sub: v[k] = x - y; break;
      case Op::Mul: v[k] = x * y; break;
      case Op::Div: v[k] = x / y; break;
      case Op::Neg: v[k] = -x; break;
      default: v[k] = std::abs(x);  // Abs: the last of the expression ops
    }
    if (std::isnan(v[k])) throw NanError(k, row);
  }
}

void OnlineMonitor::step(int64_t row) {
  ++t_;
  R_ = t_ + E_;
  const int32_t n = static_cast<int32_t>(prog_->nodes.size());
  for (int32_t k = 0; k < n; ++k) {
    int64_t lo, hi;
    range(k, t_, lo, hi);
    lo_[k] = lo;
    hi_[k] = hi;
    if (lo > hi) continue;
    if (mode_[k] == Mode::Acc) {
      compute_acc(k, hi);
      continue;
    }
    compute(k, lo, hi, row);
    const Node& nd = prog_->nodes[k];
    work_ += hi - lo + 1;  // positions written, plus those a window reads
    if (nd.op == Op::Future) work_ += (nd.hi == kInf ? R_ : std::min(R_, hi + nd.hi)) - (lo + nd.lo) + 1;
    if (nd.op == Op::Past && nd.hi != kInf) work_ += (hi - nd.lo) - std::max<int64_t>(0, lo - nd.hi) + 1;
  }
  // What parents read only moves forward, so trimming now and then keeps memory bounded
  // (by the horizon plus this period) at a fraction of the cost of trimming every step.
  if ((t_ & 63) == 63) trim();
}

void OnlineMonitor::compute(int32_t k, int64_t lo, int64_t hi, int64_t row) {
  const Node& nd = prog_->nodes[k];
  const Options& opt = prog_->options;
  Buf& out = buf_[k];
  out.cover(lo, hi);
  double* o = out.ptr(lo);
  const int64_t n = hi - lo + 1;
  const Buf* X = nd.lhs >= 0 ? &buf_[nd.lhs] : nullptr;
  const Buf* Y = nd.rhs >= 0 ? &buf_[nd.rhs] : nullptr;
  switch (nd.op) {
    case Op::Signal: {
      double v = sample_[nd.column];
      if (std::isnan(v)) {
        if (opt.check_nan) throw NanError(k, row);
        v = 0.0;  // see Options::check_nan
      }
      std::fill_n(o, n, v);
      return;
    }
    case Op::Const: std::fill_n(o, n, nd.value); return;
    case Op::Neg: { const double* x = X->ptr(lo); for (int64_t i = 0; i < n; ++i) o[i] = -x[i]; return; }
    case Op::Abs: { const double* x = X->ptr(lo); for (int64_t i = 0; i < n; ++i) o[i] = std::abs(x[i]); return; }
    case Op::Add: case Op::Sub: case Op::Mul: case Op::Div: case Op::Min: case Op::Max: {
      const double* x = X->ptr(lo);
      const double* y = Y->ptr(lo);
      for (int64_t i = 0; i < n; ++i) {
        switch (nd.op) {
          case Op::Add: o[i] = x[i] + y[i]; break;
          case Op::Sub: o[i] = x[i] - y[i]; break;
          case Op::Mul: o[i] = x[i] * y[i]; break;
          case Op::Div: o[i] = x[i] / y[i]; break;
          case Op::Min: o[i] = std::min(x[i], y[i]); break;
          default: o[i] = std::max(x[i], y[i]);
        }
      }
      if (nd.op != Op::Min && nd.op != Op::Max)
        for (int64_t i = 0; i < n; ++i)
          if (std::isnan(o[i])) {
            if (opt.check_nan) throw NanError(k, row);
            o[i] = 0.0;
          }
      return;
    }
    case Op::Future: {
      const double empty = nd.value;  // the value of an empty window
      auto x = X->fwd(lo);
      View<1, double> dst{o};
      const int64_t cut = R_ - lo;
      if (nd.agg == Agg::Min) window_kernel<Agg::Min>(x, cut, 0, n - 1, nd.lo, nd.hi, opt.boundary, empty, dst, wedge_);
      else window_kernel<Agg::Max>(x, cut, 0, n - 1, nd.lo, nd.hi, opt.boundary, empty, dst, wedge_);
      return;
    }
    case Op::Past: {
      const double empty = nd.value;  // the value of an empty window
      if (nd.hi == kInf) {  // V(p) = agg(V(p-1), x(p-a)): resume from the previous position
        for (int64_t p = lo; p <= hi; ++p) {
          double v;
          if (p < nd.lo) v = opt.boundary == Boundary::Pad ? X->at(0) : empty;
          else if (p == nd.lo) v = X->at(0);
          else {
            const double prev = p - 1 >= lo ? o[p - 1 - lo] : out.at(p - 1);
            v = nd.agg == Agg::Min ? std::min(prev, X->at(p - nd.lo)) : std::max(prev, X->at(p - nd.lo));
          }
          o[p - lo] = v;
        }
        return;
      }
      // Past windows are future windows on the reversed view: local k = hi - position.
      if (hi - nd.lo < 0) {
        std::fill_n(o, n, opt.boundary == Boundary::Pad ? X->at(0) : empty);
        return;
      }
      auto x = X->rev(hi);
      View<-1, double> dst{out.ptr(hi)};
      if (nd.agg == Agg::Min) window_kernel<Agg::Min>(x, hi, 0, n - 1, nd.lo, nd.hi, opt.boundary, empty, dst, wedge_);
      else window_kernel<Agg::Max>(x, hi, 0, n - 1, nd.lo, nd.hi, opt.boundary, empty, dst, wedge_);
      return;
    }
    case Op::UntilInf:
      until_kernel(X->fwd(lo), Y->fwd(lo), R_ - lo, 0, n - 1,
                   opt.strict_until, 0.0, View<1, double>{o});
      return;
    case Op::SinceInf: {
      const double carry = lo > 0 ? out.at(lo - 1) : 0.0;
      until_kernel(X->rev(hi), Y->rev(hi), hi, 0, n - 1,
                   opt.strict_until, carry, View<-1, double>{out.ptr(hi)});
      return;
    }
  }
}

void OnlineMonitor::compute_acc(int32_t k, int64_t hi) {
  const Node& nd = prog_->nodes[k];
  const Options& opt = prog_->options;
  Acc& acc = acc_[k];
  const int64_t L = L_[k], R = R_;
  // Positions up to min(U, R) are folded: the aggregates grow with the trace, so a
  // window far longer than the trace costs nothing.
  const int64_t width = std::min(U_[k], R) - L + 1;
  if (static_cast<int64_t>(acc.best.size()) < width) {
    acc.best.resize(width, 0.0);
    acc.pmin.resize(width, 0.0);
    acc.has.resize(width, 0);
  }
  Buf& out = buf_[k];
  out.cover(L, hi);
  if (nd.op == Op::Future) {  // agg over [tau + a, tau + b] cut at R, for tau in [L, hi]
    const Buf& X = buf_[nd.lhs];
    const bool mx = nd.agg == Agg::Max;
    auto agg = [mx](double u, double v) { return mx ? std::max(u, v) : std::min(u, v); };
    const int64_t b = nd.hi == kInf ? kUnbounded : nd.hi;
    const int64_t s = std::min(settled(nd.lhs), R);
    if (acc.consumed >= sat_add(U_[k], b)) {  // every window is complete: nothing to read
      acc.consumed = std::max(acc.consumed, s);
      return;
    }
    for (int64_t p = std::max(acc.consumed + 1, L + nd.lo); p <= s; ++p) {  // fold final values
      const double x = X.at(p);
      const int64_t tau0 = std::max(L, b >= kUnbounded ? L : p - b), tau1 = std::min(U_[k], p - nd.lo);
      for (int64_t tau = tau0; tau <= tau1; ++tau) {
        const int64_t i = tau - L;
        acc.best[i] = acc.has[i] ? agg(acc.best[i], x) : x;
        acc.has[i] = 1;
      }
      work_ += std::max<int64_t>(0, tau1 - tau0 + 1);
    }
    acc.consumed = std::max(acc.consumed, s);
    for (int64_t tau = L; tau <= hi; ++tau) {
      const int64_t i = tau - L, w0 = tau + nd.lo, w1 = std::min(sat_add(tau, b), R);
      double v;
      if (w0 > R) {
        v = opt.boundary == Boundary::Pad ? X.at(R) : nd.value;
      } else {  // the folded part, then the not-yet-final values in the window
        bool has = acc.has[i];
        v = acc.best[i];
        for (int64_t j = std::max(w0, s + 1); j <= w1; ++j) {
          v = has ? agg(v, X.at(j)) : X.at(j);
          has = true;
        }
        work_ += std::max<int64_t>(0, w1 - std::max(w0, s + 1) + 1);
      }
      *out.ptr(tau) = v;
    }
    return;
  }
  // UntilInf: best = max over j' in [tau, s] of min(q(j'), min p[tau..j'] (or [tau..j'-1])).
  const Buf& Pb = buf_[nd.lhs];
  const Buf& Qb = buf_[nd.rhs];
  const bool strict = opt.strict_until;
  const int64_t s = std::min({settled(nd.lhs), settled(nd.rhs), R});
  // One step of the recursion for tau at position j, with pm = min p[tau..j-1] (has_pm).
  auto term = [&](int64_t tau, int64_t j, double pm, bool has_pm) {
    const double q = Qb.at(j), p = Pb.at(j);
    if (strict) return has_pm ? std::min(q, pm) : q;
    return has_pm ? std::min(q, std::min(pm, p)) : std::min(q, p);
  };
  for (int64_t j = std::max(acc.consumed + 1, L); j <= s; ++j) {
    for (int64_t tau = L; tau <= std::min(U_[k], j); ++tau) {
      const int64_t i = tau - L;
      const bool has_pm = j > tau;
      const double tm = term(tau, j, acc.pmin[i], has_pm);
      acc.best[i] = acc.has[i] ? std::max(acc.best[i], tm) : tm;
      acc.has[i] = 1;
      acc.pmin[i] = has_pm ? std::min(acc.pmin[i], Pb.at(j)) : Pb.at(j);
    }
    work_ += std::max<int64_t>(0, std::min(U_[k], j) - L + 1);
  }
  acc.consumed = std::max(acc.consumed, s);
  for (int64_t tau = L; tau <= hi; ++tau) {
    const int64_t i = tau - L;
    bool has = acc.has[i];
    double best = acc.best[i];
    bool has_pm = acc.consumed >= tau;
    double pm = acc.pmin[i];
    work_ += std::max<int64_t>(0, R - std::max(tau, s + 1) + 1);
    for (int64_t j = std::max(tau, s + 1); j <= R; ++j) {
      const double tm = term(tau, j, pm, has_pm && j > tau);
      best = has ? std::max(best, tm) : tm;
      has = true;
      pm = (has_pm && j > tau) ? std::min(pm, Pb.at(j)) : Pb.at(j);
      has_pm = true;
    }
    *out.ptr(tau) = best;
  }
}

void OnlineMonitor::trim() {
  const Program& prog = *prog_;
  const int32_t n = static_cast<int32_t>(prog.nodes.size());
  std::vector<int64_t>& keep = scratch_keep_;
  keep.assign(n, kUnbounded);
  const int32_t root = n - 1;
  keep[root] = anchor_ == Anchor::Start ? P_ : t_ + 1;
  for (int32_t k = 0; k < n; ++k) {
    const Node& nd = prog.nodes[k];
    int64_t lo, hi;
    range(k, t_ + 1, lo, hi);  // reads only move forward, so next step's range bounds them
    auto read = [&](int32_t c, int64_t from) {
      if (c >= 0) keep[c] = std::min(keep[c], clamp0(from));
    };
    if (lo <= hi) read(k, lo);  // the node rewrites [lo, hi] itself
    if (mode_[k] == Mode::Acc) {
      read(nd.lhs, acc_[k].consumed + 1);
      read(nd.rhs, acc_[k].consumed + 1);
      continue;
    }
    switch (nd.op) {
      case Op::Signal: case Op::Const: break;
      case Op::Future: read(nd.lhs, lo + nd.lo); break;
      case Op::Past:
        if (nd.hi == kInf) {
          read(nd.lhs, lo - nd.lo);
          read(k, lo - 1);
        } else {
          read(nd.lhs, lo - nd.hi);
        }
        break;
      case Op::SinceInf:
        read(nd.lhs, lo);
        read(nd.rhs, lo);
        read(k, lo - 1);
        break;
      default:
        read(nd.lhs, lo);
        read(nd.rhs, lo);
    }
  }
  for (int32_t k = 0; k < n; ++k) buf_[k].trim_before(keep[k]);
}

}  // namespace stlrob
