#include "stlrob/offline.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <string>
#include <thread>

#include "stlrob/grad.hpp"
#include "stlrob/online.hpp"
#include "stlrob/parallel.hpp"
#include "stlrob/prefix.hpp"
#include "stlrob/simd.hpp"

namespace stlrob {
namespace {

// o[i] = f(x[i]) and o[i] = f(x[i], y[i]): plain loops, vectorized by the compiler (for
// each clone of evaluate, see simd.hpp).
template <class F>
inline void map1(const double* x, int64_t n, double* o, F f) {
  for (int64_t i = 0; i < n; ++i) o[i] = f(x[i]);
}
template <class F>
inline void map2(const double* x, const double* y, int64_t n, double* o, F f) {
  for (int64_t i = 0; i < n; ++i) o[i] = f(x[i], y[i]);
}
inline bool any_nan(const double* x, int64_t n) {
  int64_t bad = 0;  // an integer mask: a bool `|=` keeps the loop scalar
  for (int64_t i = 0; i < n; ++i) bad |= x[i] != x[i] ? -1 : 0;
  return bad != 0;
}

// Buffer slots: node k writes slot[k]; a slot is reused once every consumer has run.
void plan_slots(const Program& prog, std::vector<int32_t>& slot, std::vector<int32_t>& last_use) {
  const int32_t n = static_cast<int32_t>(prog.nodes.size());
  last_use.assign(n, -1);
  for (int32_t k = 0; k < n; ++k) {
    const Node& nd = prog.nodes[k];
    if (nd.lhs >= 0) last_use[nd.lhs] = k;
    if (nd.rhs >= 0) last_use[nd.rhs] = k;
  }
  last_use[n - 1] = n;  // the root stays
  slot.assign(n, -1);
  std::vector<int32_t> free_slots;
  int32_t next = 0;
  for (int32_t k = 0; k < n; ++k) {
    if (free_slots.empty()) {
      slot[k] = next++;
    } else {
      slot[k] = free_slots.back();
      free_slots.pop_back();
    }
    const Node& nd = prog.nodes[k];
    const int32_t kids[2] = {nd.lhs, nd.rhs == nd.lhs ? -1 : nd.rhs};  // Min(x, x) frees x once
    for (int32_t c : kids)
      if (c >= 0 && last_use[c] == k) free_slots.push_back(slot[c]);
    if (last_use[k] < 0) free_slots.push_back(slot[k]);  // a predicate kept only for its NaN check
  }
}

int64_t first_nan(const double* x, int64_t n) {
  for (int64_t i = 0; i < n; ++i)
    if (std::isnan(x[i])) return i;
  return -1;
}

// check_nan == false: NaNs become 0 (from index `from` on), see Options::check_nan.
void zero_nans(double* x, int64_t from, int64_t n) {
  for (int64_t i = std::max<int64_t>(from, 0); i < n; ++i)
    if (std::isnan(x[i])) x[i] = 0.0;
}

}  // namespace

Evaluator::Evaluator(std::shared_ptr<const Program> program) : prog_(std::move(program)) {
  plan_slots(*prog_, slot_, last_use_);
  for (int32_t s : slot_) n_slots_ = std::max(n_slots_, s + 1);
  // Signal nodes read only by predicates with a constant are never copied out.
  const int32_t n = static_cast<int32_t>(prog_->nodes.size());
  lazy_.assign(n, 0);
  std::vector<uint8_t> other_use(n, 0);
  for (int32_t k = 0; k < n; ++k) {
    const Node& nd = prog_->nodes[k];
    const bool fusable = is_pointwise(nd.op) && is_binary(nd.op) && nd.lhs != nd.rhs &&
                         (prog_->nodes[nd.lhs].op == Op::Const || prog_->nodes[nd.rhs].op == Op::Const);
    for (int32_t c : {nd.lhs, nd.rhs})
      if (c >= 0 && !fusable) other_use[c] = 1;
  }
  for (int32_t k = 0; k + 1 < n; ++k) lazy_[k] = prog_->nodes[k].op == Op::Signal && !other_use[k];
  // A comparison with a constant on a lazy column (Sub), read only by the next node, a
  // Min or Max (& or |) of it and a computed signal: both in one pass (no padding).
  fuse_next_.assign(n, 0);
  if (prog_->pad_front == 0 && prog_->pad_back == 0) {
    for (int32_t k = 0; k + 1 < n; ++k) {
      const Node& nd = prog_->nodes[k];
      const Node& up = prog_->nodes[k + 1];
      auto is_const = [&](int32_t c) { return prog_->nodes[c].op == Op::Const; };
      if (nd.op != Op::Sub || nd.lhs == nd.rhs || !(is_const(nd.lhs) || is_const(nd.rhs))) continue;
      const int32_t xi = is_const(nd.lhs) ? nd.rhs : nd.lhs;
      if (!lazy_[xi] || last_use_[k] != k + 1) continue;
      if (!(up.op == Op::Min || up.op == Op::Max) || up.lhs == up.rhs || (up.lhs != k && up.rhs != k)) continue;
      const int32_t other = up.lhs == k ? up.rhs : up.lhs;
      if (is_const(other) || lazy_[other]) continue;
      fuse_next_[k] = 1;
    }
  }
  own_slot_.resize(n);
  for (int32_t k = 0; k < n; ++k) own_slot_[k] = k;
  if (prog_->has_future) {
    fast_prefix_ = std::make_unique<FastPrefix>(*prog_);
    if (!fast_prefix_->applies()) fast_prefix_.reset();
  }
  if (fast_prefix_) {
    // The nodes fast_prefix reads and their operands (not a constant operand that a
    // predicate uses as a scalar; a column that only predicates read stays lazy).
    const std::vector<uint8_t>& reads = fast_prefix_->reads();
    prefix_need_ = reads;
    for (int32_t k = n - 1; k >= 0; --k) {
      const Node& nd = prog_->nodes[k];
      if (!prefix_need_[k]) continue;
      // As evaluate() does: a constant lhs (else rhs) of a binary pointwise node is a scalar.
      int32_t scalar = -1;
      if (is_pointwise(nd.op) && is_binary(nd.op) && nd.lhs != nd.rhs) {
        if (prog_->nodes[nd.lhs].op == Op::Const) scalar = nd.lhs;
        else if (prog_->nodes[nd.rhs].op == Op::Const) scalar = nd.rhs;
      }
      for (int32_t c : {nd.lhs, nd.rhs})
        if (c >= 0 && c != scalar) prefix_need_[c] = 1;
    }
    prefix_lazy_.assign(n, 0);
    for (int32_t k = 0; k < n; ++k) prefix_lazy_[k] = lazy_[k] && !reads[k];
  }
  // Chunked signals: future-only formulas whose windows look at most a chunk ahead.
  chunk_lookahead_ = prog_->has_past ? -1 : 0;
  std::vector<int64_t> need(n, 0);  // lookahead each node needs beyond a chunk
  for (int32_t k = n - 1; k >= 0; --k) {
    const Node& nd = prog_->nodes[k];
    const int64_t reach = nd.op == Op::Future ? (nd.hi == kInf ? nd.lo : nd.hi) : 0;
    for (int32_t c : {nd.lhs, nd.rhs})
      if (c >= 0) need[c] = std::max(need[c], need[k] + reach);
  }
  for (int32_t k = 0; k < n && chunk_lookahead_ >= 0; ++k) chunk_lookahead_ = std::max(chunk_lookahead_, need[k]);
  if (chunk_lookahead_ > kMaxLookahead) chunk_lookahead_ = -1;
  while (chunk_ < 8 * chunk_lookahead_) chunk_ *= 2;
  buffers_.resize(std::max<size_t>(n_slots_, prog_->nodes.size()));
  capacity_.assign(buffers_.size(), 0);
  if (prog_->has_past) mirror_ = std::make_shared<const Program>(prog_->mirrored());
}

double* Evaluator::scratch(int32_t which, int64_t size) {
  if (scratch_cap_[which] < size) {
    scratch_[which].reset(new double[size]);
    scratch_cap_[which] = size;
  }
  return scratch_[which].get();
}

double* Evaluator::buffer(int32_t slot, int64_t size) {
  if (capacity_[slot] < size) {
    buffers_[slot].reset(new double[size]);  // default-initialized: no memset
    capacity_[slot] = size;
  }
  return buffers_[slot].get();
}

std::unique_ptr<Evaluator> EvaluatorPool::acquire() {
  {
    std::lock_guard<std::mutex> lock(mutex_);
    if (!free_.empty()) {
      std::unique_ptr<Evaluator> ev = std::move(free_.back());
      free_.pop_back();
      return ev;
    }
  }
  return std::make_unique<Evaluator>(prog_);
}

void EvaluatorPool::release(std::unique_ptr<Evaluator> ev) {
  std::lock_guard<std::mutex> lock(mutex_);
  if (free_.size() < 4) free_.push_back(std::move(ev));
}

// out[i] = op(c, x[i]) (const_left) or op(x[i], c) for a strided column x; returns the
// first index whose result is NaN, or -1.  The NaN flag is an integer mask (a bool `|=`
// keeps the loop scalar), and the common strides (traces of 1-4 columns) are constants,
// so that the compiler vectorizes the loop (strided loads as loads and shuffles).
template <int64_t S, class F>
int64_t fused_column_s(const double* col, int64_t stride, int64_t n, double* out, F op) {
  const int64_t st = S > 0 ? S : stride;
  int64_t bad = 0;
  for (int64_t r = 0; r < n; ++r) {
    const double v = op(col[r * st]);
    out[r] = v;
    bad |= v != v ? -1 : 0;
  }
  return bad != 0 ? first_nan(out, n) : -1;
}
template <class F>
int64_t fused_column(const double* col, int64_t stride, int64_t n, double* out, F op) {
  switch (stride) {
    case 1: return fused_column_s<1>(col, stride, n, out, op);
    case 2: return fused_column_s<2>(col, stride, n, out, op);
    case 3: return fused_column_s<3>(col, stride, n, out, op);
    case 4: return fused_column_s<4>(col, stride, n, out, op);
    default: return fused_column_s<0>(col, stride, n, out, op);
  }
}

// out[r] = cons(pred(col[r * stride]), y[r]) (PredLeft) or cons(y[r], pred(...)); false,
// with out unspecified, when a predicate value is NaN.
template <int64_t S, bool PredLeft, class Pred, class Cons>
bool fused_consumer_s(const double* col, int64_t stride, const double* y, int64_t n, double* out, Pred pred,
                      Cons cons) {
  const int64_t st = S > 0 ? S : stride;
  int64_t bad = 0;
  for (int64_t r = 0; r < n; ++r) {
    const double p = pred(col[r * st]);
    bad |= p != p ? -1 : 0;
    out[r] = PredLeft ? cons(p, y[r]) : cons(y[r], p);
  }
  return bad == 0;
}
template <bool PredLeft, class Pred, class Cons>
bool fused_consumer(const double* col, int64_t stride, const double* y, int64_t n, double* out, Pred pred,
                    Cons cons) {
  switch (stride) {
    case 1: return fused_consumer_s<1, PredLeft>(col, stride, y, n, out, pred, cons);
    case 2: return fused_consumer_s<2, PredLeft>(col, stride, y, n, out, pred, cons);
    default: return fused_consumer_s<0, PredLeft>(col, stride, y, n, out, pred, cons);
  }
}
template <bool PredLeft, class Pred>
bool fused_consumer(Op op, const double* col, int64_t stride, const double* y, int64_t n, double* out, Pred pred) {
  if (op == Op::Min)
    return fused_consumer<PredLeft>(col, stride, y, n, out, pred, [](double a, double b) { return std::min(a, b); });
  return fused_consumer<PredLeft>(col, stride, y, n, out, pred, [](double a, double b) { return std::max(a, b); });
}

#if STLROB_MULTIVERSION
STLROB_AVX2 const double* Evaluator::evaluate_avx2(const Trace& trace, double* root_out, bool keep_all,
                                                   const Carries* carries, Carries* grab) {
  return evaluate_body(trace, root_out, keep_all, carries, grab);
}
#endif

const double* Evaluator::evaluate(const Trace& trace, double* root_out, bool keep_all, const Carries* carries,
                                  Carries* grab) {
#if STLROB_MULTIVERSION
  if (cpu_has_avx2()) return evaluate_avx2(trace, root_out, keep_all, carries, grab);
#endif
  return evaluate_body(trace, root_out, keep_all, carries, grab);
}

// The evaluation itself, inlined into both copies above.
STLROB_ALWAYS_INLINE const double* Evaluator::evaluate_body(const Trace& trace, double* root_out, bool keep_all,
                                                           const Carries* carries, Carries* grab) {
  const Program& prog = *prog_;
  // keep_all: every node in its own buffer, columns and constants materialized (for
  // fast_prefix, which reads every node's signal).
  const std::vector<int32_t>& slot = keep_all ? own_slot_ : slot_;
  const std::vector<uint8_t>& lazy = keep_all ? prefix_lazy_ : lazy_;
  const int64_t T = trace.rows, P = prog.pad_front, M = T + P + prog.pad_back;
  const Options& opt = prog.options;
  const int32_t n = static_cast<int32_t>(prog.nodes.size());
  double* g = scratch(0, M);
  double* h = scratch(1, M);
  // Constants stay scalars for pointwise consumers; others get them filled in.
  auto is_const = [&](int32_t c) { return prog.nodes[c].op == Op::Const; };
  auto filled = [&](int32_t c) {
    double* buf = buffers_[slot[c]].get();
    if (is_const(c)) std::fill_n(buf, M, prog.nodes[c].value);
    return buf;
  };
  // Node k, a predicate with a constant on a lazy column, into out (M values).
  auto predicate = [&](int32_t k, double* out) {
    const Node& nd = prog.nodes[k];
    const bool left = is_const(nd.lhs);
    const double c = prog.nodes[left ? nd.lhs : nd.rhs].value;
    const int32_t xi = left ? nd.rhs : nd.lhs;
    const double* col = trace.data + prog.nodes[xi].column;
    const int64_t st = trace.cols;
    double* dst = out + P;
    int64_t bad = -1;
    switch (nd.op) {
      case Op::Add: bad = fused_column(col, st, T, dst, [c](double v) { return v + c; }); break;
      case Op::Sub:
        bad = left ? fused_column(col, st, T, dst, [c](double v) { return c - v; })
                   : fused_column(col, st, T, dst, [c](double v) { return v - c; });
        break;
      case Op::Mul: bad = fused_column(col, st, T, dst, [c](double v) { return v * c; }); break;
      case Op::Div:
        bad = left ? fused_column(col, st, T, dst, [c](double v) { return c / v; })
                   : fused_column(col, st, T, dst, [c](double v) { return v / c; });
        break;
      case Op::Min: bad = fused_column(col, st, T, dst, [c](double v) { return std::min(v, c); }); break;
      default: bad = fused_column(col, st, T, dst, [c](double v) { return std::max(v, c); });
    }
    if (bad >= 0) {
      if (opt.check_nan) throw NanError(std::isnan(col[bad * st]) ? xi : k, bad);
      zero_nans(dst, bad, T);
    }
    std::fill_n(out, P, out[P]);
    std::fill_n(out + P + T, M - P - T, out[P + T - 1]);
  };
  for (int32_t k = 0; k < n; ++k) {
    const Node& nd = prog.nodes[k];
    if (lazy[k]) continue;  // a column read directly by its consumers
    if (keep_all && !prefix_need_[k]) continue;
    if (!keep_all && fuse_next_[k]) continue;  // computed with node k + 1 (below)
    double* out = (k == n - 1 && root_out != nullptr) ? root_out : buffer(slot[k], M);
    if (!keep_all && k > 0 && fuse_next_[k - 1]) {
      // node k = Min/Max(pred, y) or (y, pred), pred = node k - 1 = c - x or x - c on a column.
      const int32_t pk = k - 1;
      const Node& pn = prog.nodes[pk];
      const bool cleft = is_const(pn.lhs);
      const double c = prog.nodes[cleft ? pn.lhs : pn.rhs].value;
      const double* col = trace.data + prog.nodes[cleft ? pn.rhs : pn.lhs].column;
      const bool pred_lhs = nd.lhs == pk;
      const double* y = filled(pred_lhs ? nd.rhs : nd.lhs);
      auto sub_l = [c](double v) { return c - v; };
      auto sub_r = [c](double v) { return v - c; };
      const int64_t st = trace.cols;
      const bool ok = pred_lhs ? (cleft ? fused_consumer<true>(nd.op, col, st, y, T, out, sub_l)
                                        : fused_consumer<true>(nd.op, col, st, y, T, out, sub_r))
                               : (cleft ? fused_consumer<false>(nd.op, col, st, y, T, out, sub_l)
                                        : fused_consumer<false>(nd.op, col, st, y, T, out, sub_r));
      if (ok) {
        if (grab != nullptr && grab->grab[k] >= 0) grab->grabbed[k] = out[grab->grab[k]];
        continue;
      }
      // A NaN in the predicate: compute it on its own (it reports or zeroes the NaN), then node k.
      predicate(pk, buffer(slot[pk], M));
    }
    if (is_pointwise(nd.op) && is_binary(nd.op) && (is_const(nd.lhs) || is_const(nd.rhs))) {
      const bool left = is_const(nd.lhs);
      const double c = prog.nodes[left ? nd.lhs : nd.rhs].value;
      const int32_t xi = left ? nd.rhs : nd.lhs;
      if (lazy[xi]) {  // a predicate on a column: one pass over the trace
        predicate(k, out);
        continue;
      }
      const double* x = filled(xi);
      switch (nd.op) {
        case Op::Add: map1(x, M, out, [c](double v) { return v + c; }); break;
        case Op::Sub:
          if (left) map1(x, M, out, [c](double v) { return c - v; });
          else map1(x, M, out, [c](double v) { return v - c; });
          break;
        case Op::Mul: map1(x, M, out, [c](double v) { return v * c; }); break;
        case Op::Div:
          if (left) map1(x, M, out, [c](double v) { return c / v; });
          else map1(x, M, out, [c](double v) { return v / c; });
          break;
        case Op::Min: map1(x, M, out, [c](double v) { return std::min(v, c); }); break;
        default: map1(x, M, out, [c](double v) { return std::max(v, c); });
      }
    } else {
      const double* x = nd.lhs >= 0 ? filled(nd.lhs) : nullptr;
      const double* y = nd.rhs >= 0 ? filled(nd.rhs) : nullptr;
      switch (nd.op) {
        case Op::Signal: {
          const double* col = trace.data + nd.column;
          const int64_t stride = trace.cols;
          const int64_t bad = fused_column(col, stride, T, out + P, [](double v) { return v; });
          if (bad >= 0) {
            if (opt.check_nan) throw NanError(k, bad);
            zero_nans(out + P, bad, T);
          }
          std::fill_n(out, P, out[P]);
          std::fill_n(out + P + T, M - P - T, out[P + T - 1]);
          break;
        }
        case Op::Const:  // filled in when a consumer needs the buffer (or now, for keep_all)
          if (keep_all) std::fill_n(out, M, nd.value);
          break;
        case Op::Add: map2(x, y, M, out, [](double a, double b) { return a + b; }); break;
        case Op::Sub: map2(x, y, M, out, [](double a, double b) { return a - b; }); break;
        case Op::Mul: map2(x, y, M, out, [](double a, double b) { return a * b; }); break;
        case Op::Div: map2(x, y, M, out, [](double a, double b) { return a / b; }); break;
        case Op::Neg: map1(x, M, out, [](double a) { return -a; }); break;
        case Op::Abs: map1(x, M, out, [](double a) { return std::abs(a); }); break;
        case Op::Min: map2(x, y, M, out, [](double a, double b) { return std::min(a, b); }); break;
        case Op::Max: map2(x, y, M, out, [](double a, double b) { return std::max(a, b); }); break;
        case Op::Future:
        case Op::Past: {
          const double empty = nd.value;  // the value of an empty window
          const int dir = nd.op == Op::Future ? 1 : -1;
          if (nd.hi != kInf && nd.hi > nd.lo) {
            if (nd.agg == Agg::Min) sliding_window<Agg::Min>(x, M, nd.lo, nd.hi, dir, opt.boundary, empty, out, g, h);
            else sliding_window<Agg::Max>(x, M, nd.lo, nd.hi, dir, opt.boundary, empty, out, g, h);
          } else if (dir > 0 && nd.hi == kInf && carries != nullptr) {
            // An unbounded window resumed at its exact end: V[i] = agg(x[i + a], V[i + 1]).
            const double acc = carries->value[k];
            std::fill(out + carries->end[k], out + M, acc);  // past the exact end: never read
            if (nd.agg == Agg::Min) running_scan<Agg::Min>(x, nd.lo, out, carries->end[k], acc);
            else running_scan<Agg::Max>(x, nd.lo, out, carries->end[k], acc);
          } else if (dir > 0) {  // a shift or an unbounded window
            View<1, const double> in{x};
            View<1, double> dst{out};
            if (nd.agg == Agg::Min) window_kernel<Agg::Min>(in, M - 1, 0, M - 1, nd.lo, nd.hi, opt.boundary, empty, dst, wedge_);
            else window_kernel<Agg::Max>(in, M - 1, 0, M - 1, nd.lo, nd.hi, opt.boundary, empty, dst, wedge_);
          } else {
            View<-1, const double> in{x + (M - 1)};
            View<-1, double> dst{out + (M - 1)};
            if (nd.agg == Agg::Min) window_kernel<Agg::Min>(in, M - 1, 0, M - 1, nd.lo, nd.hi, opt.boundary, empty, dst, wedge_);
            else window_kernel<Agg::Max>(in, M - 1, 0, M - 1, nd.lo, nd.hi, opt.boundary, empty, dst, wedge_);
          }
          break;
        }
        case Op::UntilInf:
          if (carries != nullptr) {  // resume at the exact end: see signal_chunked
            std::fill(out + carries->end[k], out + M, carries->value[k]);  // past the exact end: never read
            until_kernel(View<1, const double>{x}, View<1, const double>{y}, kUnbounded, 0, carries->end[k] - 1,
                         opt.strict_until, carries->value[k], View<1, double>{out});
            break;
          }
          until_kernel(View<1, const double>{x}, View<1, const double>{y}, M - 1, 0, M - 1, opt.strict_until, 0.0,
                       View<1, double>{out});
          break;
        case Op::SinceInf:
          until_kernel(View<-1, const double>{x + (M - 1)}, View<-1, const double>{y + (M - 1)}, M - 1, 0, M - 1,
                       opt.strict_until, 0.0, View<-1, double>{out + (M - 1)});
          break;
      }
    }
    if (grab != nullptr && grab->grab[k] >= 0) grab->grabbed[k] = out[grab->grab[k]];
    if (nd.op == Op::Add || nd.op == Op::Sub || nd.op == Op::Mul || nd.op == Op::Div) {
      if (any_nan(out, M)) {
        if (opt.check_nan) throw NanError(k, std::clamp<int64_t>(first_nan(out, M) - P, 0, T - 1));
        zero_nans(out, 0, M);
      }
    }
  }
  if (root_out != nullptr && is_const(n - 1)) std::fill_n(root_out, M, prog.nodes[n - 1].value);
  if (keep_all) return nullptr;  // the caller reads the buffers
  return root_out != nullptr ? root_out : filled(n - 1);
}

void Evaluator::signal(const Trace& trace, double* out) {
  if (trace.rows <= 0) throw std::invalid_argument("empty trajectory");
  if (chunking_ && chunk_lookahead_ >= 0 && trace.rows > 4 * chunk_) {
    try {
      signal_chunked(trace, out);
      return;
    } catch (const NanError&) {  // report the first NaN of the whole trace, as below
      if (prog_->options.check_nan) evaluate(trace, out);
      throw;
    }
  }
  if (prog_->pad_front == 0 && prog_->pad_back == 0) {
    evaluate(trace, out);  // the root writes straight into out
    return;
  }
  const double* root = evaluate(trace);
  std::copy_n(root + prog_->pad_front, trace.rows, out);
}

// Future-only formulas on long traces, backwards over chunks of chunk_ outputs, so that
// every buffer stays in cache.  A chunk [c0, c1) is evaluated on the rows [c0, e) with
// e = c1 + lookahead; a node's values are exact up to its `end` (e, minus what its windows
// look ahead), which covers what its parents read, and unbounded scans restart at their
// end from the value the later chunk computed there (their carry).
void Evaluator::signal_chunked(const Trace& trace, double* out) {
  const Program& prog = *prog_;
  const int32_t n = static_cast<int32_t>(prog.nodes.size());
  const int64_t T = trace.rows;
  Carries carries{std::vector<int64_t>(n), std::vector<double>(n, 0.0), std::vector<int64_t>(n, -1),
                  std::vector<double>(n, 0.0)};
  std::vector<int64_t> next_end(n);
  auto ends = [&](int64_t c0, int64_t e, std::vector<int64_t>& end) {  // local exact ends
    for (int32_t k = 0; k < n; ++k) {
      const Node& nd = prog.nodes[k];
      int64_t x = e - c0;
      for (int32_t c : {nd.lhs, nd.rhs})
        if (c >= 0) x = std::min(x, end[c]);
      if (nd.op == Op::Future) x -= nd.hi == kInf ? nd.lo : nd.hi;
      end[k] = e == T ? e - c0 : x;  // at the end of the trace every value is exact
    }
  };
  for (int64_t c1 = T; c1 > 0;) {
    const int64_t c0 = std::max<int64_t>(0, c1 - chunk_);
    const int64_t e = std::min(T, c1 + chunk_lookahead_);
    ends(c0, e, carries.end);
    // The next chunk's scans restart at their exact ends, inside this chunk: grab the
    // values there as the nodes are computed.
    const int64_t c0n = std::max<int64_t>(0, c0 - chunk_);
    if (c0 > 0) ends(c0n, std::min(T, c0 + chunk_lookahead_), next_end);
    for (int32_t k = 0; k < n; ++k) {
      const Op op = prog.nodes[k].op;
      const bool scan = (op == Op::Future && prog.nodes[k].hi == kInf) || op == Op::UntilInf;
      const int64_t pos = c0n + next_end[k];  // absolute
      carries.grab[k] = c0 > 0 && scan && pos >= c0 && pos < c0 + carries.end[k] ? pos - c0 : -1;
    }
    Trace part{trace.data + c0 * trace.cols, e - c0, trace.cols};
    // The last chunk ends the trace: its scans start there.
    const double* root = evaluate(part, nullptr, /*keep_all=*/false, e == T ? nullptr : &carries, &carries);
    std::copy_n(root, c1 - c0, out + c0);
    if (c0 == 0) break;
    for (int32_t k = 0; k < n; ++k)
      if (carries.grab[k] >= 0) carries.value[k] = carries.grabbed[k];
    c1 = c0;
  }
}

void Evaluator::suffix(const Trace& trace, double* out) {
  if (!prog_->has_past) return signal(trace, out);
  if (trace.rows <= 0) throw std::invalid_argument("empty trajectory");
  // suffix[t] is the mirrored formula at the newest position of the reversed prefix
  // s_{T-1} .. s_t (docs/engine.md).
  OnlineMonitor mon(mirror_, Anchor::Newest);
  for (int64_t k = 0; k < trace.rows; ++k) {
    const int64_t r = trace.rows - 1 - k;
    out[r] = mon.push(trace.data + r * trace.cols, r);
  }
}

void Evaluator::prefix(const Trace& trace, double* out) {
  if (trace.rows <= 0) throw std::invalid_argument("empty trajectory");
  if (!prog_->has_future) {
    // Without future operators rho(s_0..s_t, 0, phi) only sees s_0 (the whole trace is
    // still evaluated once, so that a NaN anywhere is reported).
    if (prog_->options.check_nan) evaluate(trace);
    Trace first{trace.data, 1, trace.cols};
    const double* root = evaluate(first);
    std::fill_n(out, trace.rows, root[prog_->pad_front]);
    return;
  }
  if (fast_prefix_) {  // the common shape: vectorized passes over chunks of the trace
    prefix_signals_.resize(prog_->nodes.size());
    auto slice = [this, &trace](int64_t lo, int64_t hi) -> const std::vector<const double*>& {
      Trace part{trace.data + lo * trace.cols, hi - lo, trace.cols};
      try {
        evaluate(part, nullptr, /*keep_all=*/true);
      } catch (const NanError& err) {
        throw NanError(err.node, err.index + lo);
      }
      for (size_t k = 0; k < prefix_signals_.size(); ++k) prefix_signals_[k] = buffers_[own_slot_[k]].get();
      return prefix_signals_;
    };
    fast_prefix_->run(slice, trace.rows, out);
    return;
  }
  OnlineMonitor mon(prog_, Anchor::Start);
  for (int64_t r = 0; r < trace.rows; ++r) out[r] = mon.push(trace.data + r * trace.cols, r);
}

void Evaluator::run(Output what, const Trace& trace, double* out) {
  switch (what) {
    case Output::Signal: return signal(trace, out);
    case Output::Suffix: return suffix(trace, out);
    case Output::Prefix: return prefix(trace, out);
  }
}

using detail::check_lengths;
using detail::parallel_episodes;

void run_batch(std::shared_ptr<const Program> program, Output what, const Trace& rows,
               const std::vector<int64_t>& lengths, int threads, double* out) {
  check_lengths(rows, lengths);
  auto each = [&](int64_t e0, int64_t e1, const std::vector<int64_t>& start, const std::atomic<bool>& cancel) {
    Evaluator ev(program);
    for (int64_t e = e0; e < e1 && !cancel; ++e) {
      Trace ep{rows.data + start[e] * rows.cols, lengths[e], rows.cols};
      try {
        ev.run(what, ep, out + start[e]);
      } catch (const NanError& err) {
        throw NanError(err.node, err.index + start[e]);
      }
    }
  };
  parallel_episodes(lengths, threads, each);
}

void robustness_batch(std::shared_ptr<const Program> program, const Trace& rows,
                      const std::vector<int64_t>& lengths, int threads, double* out) {
  check_lengths(rows, lengths);
  auto each = [&](int64_t e0, int64_t e1, const std::vector<int64_t>& start, const std::atomic<bool>& cancel) {
    Evaluator ev(program);
    std::vector<double> sig;
    for (int64_t e = e0; e < e1 && !cancel; ++e) {
      Trace ep{rows.data + start[e] * rows.cols, lengths[e], rows.cols};
      sig.resize(lengths[e]);
      try {
        ev.signal(ep, sig.data());
      } catch (const NanError& err) {
        throw NanError(err.node, err.index + start[e]);
      }
      out[e] = sig[0];
    }
  };
  parallel_episodes(lengths, threads, each);
}

void vjp_batch(std::shared_ptr<const Program> program, Output what, const Trace& rows,
               const std::vector<int64_t>& lengths, int threads, const double* g, double* out) {
  check_lengths(rows, lengths);
  auto each = [&](int64_t e0, int64_t e1, const std::vector<int64_t>& start, const std::atomic<bool>& cancel) {
    Gradient grad(program);
    for (int64_t e = e0; e < e1 && !cancel; ++e) {
      Trace ep{rows.data + start[e] * rows.cols, lengths[e], rows.cols};
      try {
        grad.vjp(what, ep, g + start[e], out + start[e] * rows.cols);
      } catch (const NanError& err) {
        throw NanError(err.node, err.index + start[e]);
      }
    }
  };
  parallel_episodes(lengths, threads, each);
}

}  // namespace stlrob
