#include "stlrob/prefix.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <memory>

#include "stlrob/kernels.hpp"

namespace stlrob {
namespace {

constexpr double kInfD = std::numeric_limits<double>::infinity();
constexpr int64_t kMaxBulkHorizon = 256;

// Roles: the top of the formula (evaluated at position 0 for every cut t) and the bulk
// below its temporal operators (finite horizon, evaluated at every position).
struct Shape {
  std::vector<uint8_t> top, bulk;
  bool ok = true;
};

Shape classify(const Program& prog) {
  const int32_t n = static_cast<int32_t>(prog.nodes.size());
  Shape s;
  s.top.assign(n, 0);
  s.bulk.assign(n, 0);
  if (prog.has_past) {
    s.ok = false;
    return s;
  }
  s.top[n - 1] = 1;
  for (int32_t k = n - 1; k >= 0; --k) {
    const Node& nd = prog.nodes[k];
    const bool temporal = nd.op == Op::Future || nd.op == Op::UntilInf;
    if (s.top[k]) {
      if (temporal) {
        for (int32_t c : {nd.lhs, nd.rhs})
          if (c >= 0) s.bulk[c] = 1;
        if (nd.op == Op::UntilInf && (prog.horizon[nd.lhs] != 0 || prog.horizon[nd.rhs] != 0)) s.ok = false;
      } else if (prog.horizon[k] > 0 && !(nd.op == Op::Neg || nd.op == Op::Min || nd.op == Op::Max)) {
        s.ok = false;  // only Boolean connectives combine top-level temporal operators
      } else if (prog.horizon[k] > 0) {
        for (int32_t c : {nd.lhs, nd.rhs})
          if (c >= 0) s.top[c] = 1;
      }
    }
    if (s.bulk[k]) {
      // An unbounded operator inside, or one whose W arrays (horizon x chunk values)
      // would cost more than the online monitor's recomputation.
      if (prog.horizon[k] > kMaxBulkHorizon) s.ok = false;
      for (int32_t c : {nd.lhs, nd.rhs})
        if (c >= 0) s.bulk[c] = 1;
    }
  }
  return s;
}

template <class F>
void for_range(int64_t lo, int64_t hi, F f) {
  for (int64_t i = lo; i < hi; ++i) f(i);
}

// Positions are absolute; a node's W arrays cover [lo, hi[node]) of the current chunk.
struct Context {
  const Program& prog;
  explicit Context(const Program& p) : prog(p) {}
  std::vector<const double*> sig;  // node signals on the current slice of the trace
  int64_t slo = 0;                 // first position of that slice
  std::vector<double> first;       // node values at position 0 (first slice)
  int64_t T;
  bool pad;
  std::vector<std::vector<std::vector<double>>> W;  // W[node][k][p - lo] = value at p cut at p + k
  std::vector<int64_t> hi;  // per node: one past the last position needed in this chunk
  std::vector<uint8_t> built;
  std::vector<double> run, pmin;  // per top node: scan state carried across chunks
  std::vector<std::vector<double>> memo;  // per top node: its series in the current chunk
  std::vector<int64_t> memo_chunk;
  int64_t lo = 0;

  // Node c at offset k as an absolutely indexed view: its W array, or its whole-trace
  // signal once k >= horizon.
  View<1, const double> at(int32_t c, int64_t k) const {
    if (k < prog.horizon[c]) return {W[c][k].data(), lo};
    return {sig[c], slo};
  }

  // W arrays of a bulk node over [lo, hi[k]) (children first).
  void build(int32_t k) {
    const int64_t h = prog.horizon[k];
    if (h == 0 || built[k]) return;
    built[k] = 1;
    const Node& nd = prog.nodes[k];
    for (int32_t c : {nd.lhs, nd.rhs})
      if (c >= 0) build(c);
    W[k].resize(h);
    for (int64_t off = 0; off < h; ++off) {
      const int64_t p1 = std::min(hi[k], T - off);  // positions whose cut p + off is in the trace
      W[k][off].resize(std::max<int64_t>(hi[k] - lo, 0));
      View<1, double> out{W[k][off].data(), lo};
      if (nd.op == Op::Future) {
        window(k, nd, off, out, p1);
        continue;
      }
      const View<1, const double> x = at(nd.lhs, off);
      const View<1, const double> y = nd.rhs >= 0 ? at(nd.rhs, off) : x;
      switch (nd.op) {
        case Op::Neg: for_range(lo, p1, [&](int64_t p) { out[p] = -x[p]; }); break;
        case Op::Min: for_range(lo, p1, [&](int64_t p) { out[p] = std::min(x[p], y[p]); }); break;
        default: for_range(lo, p1, [&](int64_t p) { out[p] = std::max(x[p], y[p]); });  // Max
      }
    }
  }

  // Future[a,b] at offset `off`: agg over j in [a, min(b, off)] of child(off - j)[p + j];
  // with padding, a window reaching past the cut also reads the child at the cut.
  void window(int32_t k, const Node& nd, int64_t off, View<1, double> out, int64_t p1) {
    const bool mx = nd.agg == Agg::Max;
    const int64_t a = nd.lo, b = nd.hi;
    const int32_t c = nd.lhs;
    const int64_t last = std::min(b, off);
    // out[p] = agg(from[p], x[p + j]): each pass folds one element into the windows.
    auto fold = [&](View<1, const double> from, View<1, const double> x, int64_t j) {
      if (mx) for_range(lo, p1, [&](int64_t p) { out[p] = std::max(from[p], x[p + j]); });
      else for_range(lo, p1, [&](int64_t p) { out[p] = std::min(from[p], x[p + j]); });
    };
    if (a > last) {  // every window is past the cut
      if (pad) {
        const View<1, const double> x0 = at(c, 0);
        for_range(lo, p1, [&](int64_t p) { out[p] = x0[p + off]; });
      } else {
        for_range(lo, p1, [&](int64_t p) { out[p] = nd.value; });
      }
      return;
    }
    if (prog.horizon[c] == 0 && off > a) {  // one element more than at off - 1 (off <= b here)
      fold({W[k][off - 1].data(), lo}, at(c, 0), off);
      return;
    }
    const View<1, const double> first = at(c, off - a);
    View<1, const double> from{first.p, first.off - a};  // from[p] = first[p + a]
    const View<1, const double> self{out.p, out.off};
    for (int64_t j = a + 1; j <= last; ++j, from = self) fold(from, at(c, off - j), j);
    if (pad && b > off) {  // the clamped part: the child at the cut
      fold(from, at(c, 0), off);
      from = self;
    }
    if (from.p != self.p) for_range(lo, p1, [&](int64_t p) { out[p] = from[p]; });
  }

  // Which positions each bulk node is needed at for outputs t in [t0, t1).
  void plan(int32_t k, int64_t need_hi) {
    need_hi = std::min(need_hi, T);
    if (need_hi <= hi[k]) return;
    hi[k] = need_hi;
    const Node& nd = prog.nodes[k];
    const int64_t reach = nd.op == Op::Future ? nd.hi : 0;
    for (int32_t c : {nd.lhs, nd.rhs})
      if (c >= 0 && prog.horizon[c] > 0) plan(c, need_hi + reach);
  }

  // The prefix of a top node for cuts t in [t0, t1): its value at position 0.  Computed
  // once per chunk (a node can be shared, and the scans carry state between chunks).
  const double* series(int32_t k, int64_t t0, int64_t t1) {
    std::vector<double>& out = memo[k];
    if (memo_chunk[k] == t0) return out.data();
    memo_chunk[k] = t0;
    const int64_t n = t1 - t0;
    out.resize(n);
    const Node& nd = prog.nodes[k];
    if (prog.horizon[k] == 0) {  // only s_0 matters
      std::fill_n(out.data(), n, first[k]);
    } else if (nd.op == Op::Future) {
      top_window(k, nd, t0, t1, out.data());
    } else if (nd.op == Op::UntilInf) {
      top_until(k, nd, t0, t1, out.data());
    } else {
      const double* x = series(nd.lhs, t0, t1);
      if (nd.op == Op::Neg) {
        for_range(0, n, [&](int64_t i) { out[i] = -x[i]; });
      } else {
        const double* y = series(nd.rhs, t0, t1);
        if (nd.op == Op::Min) for_range(0, n, [&](int64_t i) { out[i] = std::min(x[i], y[i]); });
        else for_range(0, n, [&](int64_t i) { out[i] = std::max(x[i], y[i]); });
      }
    }
    return out.data();
  }

  // G/F[a,b] at position 0, cut at t: the child's final values on [a, min(b, t - h)]
  // (a running aggregate, carried from chunk to chunk) and its values cut at t on the
  // last h positions (the W arrays).
  void top_window(int32_t k, const Node& nd, int64_t t0, int64_t t1, double* out) {
    const int32_t c = nd.lhs;
    // A child Min/Max (G(p & q), F(p | q), ...) whose W arrays nothing has built is folded
    // in from its operands' arrays as it is computed (the same operations, one pass less
    // per offset); with padding, the windows past the cut read W[c][0] (below).
    const Node& cn = prog.nodes[c];
    const bool inline_child = (cn.op == Op::Min || cn.op == Op::Max) && !built[c] && prog.horizon[c] > 0 &&
                              !(pad && nd.lo > 0);
    if (inline_child) {
      build(cn.lhs);
      build(cn.rhs);
    } else {
      build(c);
    }
    const bool mx = nd.agg == Agg::Max;
    const int64_t a = nd.lo, b = nd.hi == kInf ? kUnbounded : nd.hi, h = prog.horizon[c];
    // acc: agg of the child over [a, min(b, t - h)], growing for t - h in [a, b].
    double acc = run[k];
    const int64_t s0 = std::clamp(sat_add(a, h), t0, t1), s1 = std::clamp(sat_add(b, h) + 1, t0, t1);
    std::fill(out, out + (s0 - t0), acc);
    if (s1 > s0) {  // a forward scan: running_scan on the views reversed from t = s1 - 1
      const View<-1, const double> x{sig[c] + (s1 - 1 - h - slo)};
      const View<-1, double> o{out + (s1 - 1 - t0)};
      acc = mx ? running_scan<Agg::Max>(x, 0, o, s1 - s0, acc) : running_scan<Agg::Min>(x, 0, o, s1 - s0, acc);
    }
    std::fill(out + (s1 - t0), out + (t1 - t0), acc);
    run[k] = acc;
    for (int64_t off = 0; off < h; ++off) {  // j = t - off in (t - h, t] and in [a, b]
      const int64_t lo_t = std::max(t0, a + off), hi_t = std::min(t1, sat_add(b, off) + 1);
      if (inline_child) {
        const View<1, const double> x = at(cn.lhs, off), y = at(cn.rhs, off);
        auto fold = [&](auto agg, auto op) {
          for_range(lo_t, hi_t, [&](int64_t t) { out[t - t0] = agg(out[t - t0], op(x[t - off], y[t - off])); });
        };
        auto mn = [](double u, double v) { return std::min(u, v); };
        auto mxf = [](double u, double v) { return std::max(u, v); };
        if (mx) {
          if (cn.op == Op::Max) fold(mxf, mxf);
          else fold(mxf, mn);
        } else if (cn.op == Op::Max) {
          fold(mn, mxf);
        } else {
          fold(mn, mn);
        }
        continue;
      }
      const View<1, const double> w{W[c][off].data(), lo};
      if (mx) for_range(lo_t, hi_t, [&](int64_t t) { out[t - t0] = std::max(out[t - t0], w[t - off]); });
      else for_range(lo_t, hi_t, [&](int64_t t) { out[t - t0] = std::min(out[t - t0], w[t - off]); });
    }
    const View<1, const double> s{sig[c], slo};
    for (int64_t t = t0; t < std::min(a, t1); ++t)  // the window is past the cut
      out[t - t0] = pad ? (h > 0 ? W[c][0][t - lo] : s[t]) : nd.value;
  }

  // p U q at position 0 with p, q of horizon 0: best so far of min(q[t], min p[0..t])
  // (nonstrict) or min(q[t], min p[0..t-1]) (strict; q[0] alone at t = 0).
  void top_until(int32_t k, const Node& nd, int64_t t0, int64_t t1, double* out) {
    const View<1, const double> p{sig[nd.lhs], slo}, q{sig[nd.rhs], slo};
    const bool strict = prog.options.strict_until;
    double pm = pmin[k], best = run[k];
    for (int64_t t = t0; t < t1; ++t) {
      const double before = pm;
      pm = std::min(pm, p[t]);
      const double term = strict ? (t == 0 ? q[0] : std::min(q[t], before)) : std::min(q[t], pm);
      best = std::max(best, term);
      out[t - t0] = best;
    }
    pmin[k] = pm;
    run[k] = best;
  }
};

}  // namespace

struct FastPrefix::State {
  explicit State(const Program& prog) : shape(classify(prog)), ctx(prog) {}
  Shape shape;
  std::vector<uint8_t> reads;
  Context ctx;
};

FastPrefix::FastPrefix(const Program& prog) : st_(std::make_unique<State>(prog)) {
  const int32_t n = static_cast<int32_t>(prog.nodes.size());
  const Shape& shape = st_->shape;
  // What the passes read of the slice signals: the operands of bulk nodes with W arrays
  // (horizon > 0), of top windows (their final values) and of top untils, and top nodes
  // of horizon 0 (their value at position 0).  Not the operands of a predicate: a column
  // that only predicates read stays in the trace (one fused pass, no copy).
  std::vector<uint8_t>& reads = st_->reads;
  reads.assign(n, 0);
  for (int32_t k = 0; k < n; ++k) {
    const Node& nd = prog.nodes[k];
    if (shape.top[k] && prog.horizon[k] == 0) reads[k] = 1;
    const bool temporal_top = shape.top[k] && (nd.op == Op::Future || nd.op == Op::UntilInf);
    if (temporal_top || (shape.bulk[k] && prog.horizon[k] > 0))
      for (int32_t c : {nd.lhs, nd.rhs})
        if (c >= 0) reads[c] = 1;
  }
}

FastPrefix::~FastPrefix() = default;

bool FastPrefix::applies() const { return st_->shape.ok; }
const std::vector<uint8_t>& FastPrefix::reads() const { return st_->reads; }

void FastPrefix::run(const SliceEvaluator& evaluate, int64_t T, double* out) {
  const Shape& shape = st_->shape;
  Context& ctx = st_->ctx;
  const Program& prog = ctx.prog;
  const int32_t n = static_cast<int32_t>(prog.nodes.size());
  ctx.T = T;
  ctx.pad = prog.options.boundary == Boundary::Pad;
  ctx.W.resize(n);
  ctx.run.resize(n);
  ctx.pmin.assign(n, kInfD);
  ctx.memo.resize(n);
  ctx.memo_chunk.assign(n, -1);
  for (int32_t k = 0; k < n; ++k)
    ctx.run[k] = prog.nodes[k].op == Op::Future && prog.nodes[k].agg == Agg::Min ? kInfD : -kInfD;
  int64_t lookback = 0;  // the W arrays of a top window's child reach h positions back
  for (int32_t k = 0; k < n; ++k)
    if (shape.top[k] && prog.nodes[k].op == Op::Future) lookback = std::max(lookback, prog.horizon[prog.nodes[k].lhs]);
  constexpr int64_t kChunk = 1024;  // outputs per chunk: every array stays in cache
  for (int64_t t0 = 0; t0 < T; t0 += kChunk) {
    const int64_t t1 = std::min(T, t0 + kChunk);
    ctx.lo = std::max<int64_t>(0, t0 - lookback);
    ctx.hi.assign(n, 0);
    ctx.built.assign(n, 0);
    for (int32_t k = 0; k < n; ++k)
      if (shape.top[k] && prog.nodes[k].op == Op::Future) ctx.plan(prog.nodes[k].lhs, t1);
    // The slice of the trace whose node values are exact at every position used: a
    // node of horizon h at position p reads the trace up to p + h.
    int64_t end = t1;
    for (int32_t k = 0; k < n; ++k)
      if (ctx.hi[k] > 0) end = std::max(end, sat_add(ctx.hi[k], prog.horizon[k]));
    end = std::min(T, std::max(end, t1 + lookback));
    ctx.slo = ctx.lo;
    ctx.sig = evaluate(ctx.slo, end);
    if (t0 == 0) {
      ctx.first.resize(n);
      for (int32_t k = 0; k < n; ++k)
        ctx.first[k] = prog.nodes[k].op == Op::Const ? prog.nodes[k].value
                       : st_->reads[k]              ? ctx.sig[k][0]
                                                    : 0.0;  // never read
    }
    std::copy_n(ctx.series(prog.root(), t0, t1), t1 - t0, out + t0);
  }
}

}  // namespace stlrob
