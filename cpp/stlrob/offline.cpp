#include "stlrob/offline.hpp"

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <thread>

#include "stlrob/online.hpp"

namespace stlrob {
namespace {

using Arr = Eigen::Map<Eigen::ArrayXd>;
using CArr = Eigen::Map<const Eigen::ArrayXd>;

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
    if (last_use[k] < 0) free_slots.push_back(slot[k]);  // unused result (cannot happen for CSE'd programs)
  }
}

int64_t first_nan(const double* x, int64_t n) {
  for (int64_t i = 0; i < n; ++i)
    if (std::isnan(x[i])) return i;
  return -1;
}

}  // namespace

Evaluator::Evaluator(std::shared_ptr<const Program> program) : prog_(std::move(program)) {
  plan_slots(*prog_, slot_, last_use_);
  if (prog_->has_past) mirror_ = std::make_shared<const Program>(prog_->mirrored());
}

const std::vector<double>& Evaluator::evaluate(const Trace& trace) {
  const Program& prog = *prog_;
  const std::vector<int32_t>& slot = slot_;
  const int64_t T = trace.rows, P = prog.pad_front, M = T + P + prog.pad_back;
  const Options& opt = prog.options;
  const int32_t n = static_cast<int32_t>(prog.nodes.size());
  int32_t n_slots = 0;
  for (int32_t s : slot) n_slots = std::max(n_slots, s + 1);
  if (static_cast<int32_t>(buffers_.size()) < n_slots) buffers_.resize(n_slots);
  for (int32_t k = 0; k < n; ++k) {
    const Node& nd = prog.nodes[k];
    std::vector<double>& buf = buffers_[slot[k]];
    buf.resize(M);
    double* out = buf.data();
    const double* x = nd.lhs >= 0 ? buffers_[slot[nd.lhs]].data() : nullptr;
    const double* y = nd.rhs >= 0 ? buffers_[slot[nd.rhs]].data() : nullptr;
    Arr o(out, M);
    switch (nd.op) {
      case Op::Signal: {
        const double* col = trace.data + nd.column;
        for (int64_t i = 0; i < M; ++i) {
          const int64_t r = std::clamp<int64_t>(i - P, 0, T - 1);
          const double v = col[r * trace.cols];
          if (std::isnan(v)) throw NanError(k, r);
          out[i] = v;
        }
        break;
      }
      case Op::Const: o.setConstant(nd.value); break;
      case Op::Add: o = CArr(x, M) + CArr(y, M); break;
      case Op::Sub: o = CArr(x, M) - CArr(y, M); break;
      case Op::Mul: o = CArr(x, M) * CArr(y, M); break;
      case Op::Div: o = CArr(x, M) / CArr(y, M); break;
      case Op::Neg: o = -CArr(x, M); break;
      case Op::Abs: o = CArr(x, M).abs(); break;
      case Op::Min: o = CArr(x, M).min(CArr(y, M)); break;
      case Op::Max: o = CArr(x, M).max(CArr(y, M)); break;
      case Op::Future:
      case Op::Past: {
        const double empty = nd.value;  // the value of an empty window
        if (nd.op == Op::Future) {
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
        until_kernel(View<1, const double>{x}, View<1, const double>{y}, M - 1, 0, M - 1, opt.strict_until,
                     opt.boundary, nd.value, 0.0, View<1, double>{out});
        break;
      case Op::SinceInf:
        until_kernel(View<-1, const double>{x + (M - 1)}, View<-1, const double>{y + (M - 1)}, M - 1, 0, M - 1,
                     opt.strict_until, opt.boundary, nd.value, 0.0, View<-1, double>{out + (M - 1)});
        break;
    }
    if (nd.op == Op::Add || nd.op == Op::Sub || nd.op == Op::Mul || nd.op == Op::Div) {
      if (o.isNaN().any()) {
        throw NanError(k, std::clamp<int64_t>(first_nan(out, M) - P, 0, T - 1));
      }
    }
  }
  return buffers_[slot[n - 1]];
}

void Evaluator::signal(const Trace& trace, double* out) {
  if (trace.rows <= 0) throw std::invalid_argument("empty trajectory");
  const std::vector<double>& root = evaluate(trace);
  std::copy_n(root.data() + prog_->pad_front, trace.rows, out);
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
    // Without future operators rho(s_0..s_t, 0, phi) only sees s_0.
    Trace first{trace.data, 1, trace.cols};
    const std::vector<double>& root = evaluate(first);
    std::fill_n(out, trace.rows, root[prog_->pad_front]);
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

namespace {

template <class Work>
void parallel_episodes(const std::vector<int64_t>& lengths, int threads, Work work) {
  const int64_t episodes = static_cast<int64_t>(lengths.size());
  std::vector<int64_t> start(episodes + 1, 0);
  for (int64_t e = 0; e < episodes; ++e) start[e + 1] = start[e] + lengths[e];
  threads = std::max(1, std::min<int>(threads, static_cast<int>(std::max<int64_t>(1, episodes))));
  if (threads == 1) {
    work(0, episodes, start);
    return;
  }
  // Contiguous blocks of episodes with about equal numbers of rows.
  std::vector<int64_t> cut(threads + 1, episodes);
  cut[0] = 0;
  for (int k = 1; k < threads; ++k) {
    const int64_t target = start[episodes] * k / threads;
    cut[k] = std::lower_bound(start.begin(), start.end(), target) - start.begin();
    cut[k] = std::clamp<int64_t>(cut[k], cut[k - 1], episodes);
  }
  std::vector<std::thread> pool;
  std::vector<std::exception_ptr> errors(threads);
  for (int k = 0; k < threads; ++k) {
    pool.emplace_back([&, k] {
      try {
        work(cut[k], cut[k + 1], start);
      } catch (...) {
        errors[k] = std::current_exception();
      }
    });
  }
  for (auto& th : pool) th.join();
  for (auto& err : errors)
    if (err) std::rethrow_exception(err);
}

void check_lengths(const Trace& rows, const std::vector<int64_t>& lengths) {
  int64_t total = 0;
  for (int64_t len : lengths) {
    if (len <= 0) throw std::invalid_argument("episode lengths must be positive");
    total += len;
  }
  if (total != rows.rows)
    throw std::invalid_argument("episode lengths sum to " + std::to_string(total) + " but there are " +
                                std::to_string(rows.rows) + " rows");
}

}  // namespace

void run_batch(std::shared_ptr<const Program> program, Output what, const Trace& rows,
               const std::vector<int64_t>& lengths, int threads, double* out) {
  check_lengths(rows, lengths);
  parallel_episodes(lengths, threads, [&](int64_t e0, int64_t e1, const std::vector<int64_t>& start) {
    Evaluator ev(program);
    for (int64_t e = e0; e < e1; ++e) {
      Trace ep{rows.data + start[e] * rows.cols, lengths[e], rows.cols};
      try {
        ev.run(what, ep, out + start[e]);
      } catch (const NanError& err) {
        throw NanError(err.node, err.index + start[e]);
      }
    }
  });
}

void robustness_batch(std::shared_ptr<const Program> program, const Trace& rows,
                      const std::vector<int64_t>& lengths, int threads, double* out) {
  check_lengths(rows, lengths);
  parallel_episodes(lengths, threads, [&](int64_t e0, int64_t e1, const std::vector<int64_t>& start) {
    Evaluator ev(program);
    std::vector<double> sig;
    for (int64_t e = e0; e < e1; ++e) {
      Trace ep{rows.data + start[e] * rows.cols, lengths[e], rows.cols};
      sig.resize(lengths[e]);
      try {
        ev.signal(ep, sig.data());
      } catch (const NanError& err) {
        throw NanError(err.node, err.index + start[e]);
      }
      out[e] = sig[0];
    }
  });
}

}  // namespace stlrob
