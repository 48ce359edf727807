// The streaming monitor: one sample at a time, the robustness of the trace so far.
//
// After samples s_0..s_t have been pushed, a node's value at position p of the trace so
// far is final once p + horizon <= t; the positions after that (its "frontier") are
// recomputed at every step from the children's values.  Each node keeps just the
// positions its parents will still read, so memory is bounded by the formula's horizon
// when its operators are bounded.  Unbounded future operators whose parents only ask for
// a fixed set of positions (the usual case: G(...) or F(...) at the top) keep one running
// aggregate per asked position instead of their whole history.  docs/engine.md states
// the cost of each case.
#pragma once

#include <cstdint>
#include <memory>
#include <vector>

#include "stlrob/kernels.hpp"
#include "stlrob/program.hpp"

namespace stlrob {

// Which position of the trace so far the monitor reports: the first (the prefix
// robustness of Definition 1) or the newest (used for suffixes of past formulas, on the
// mirrored formula and the reversed trace).
enum class Anchor { Start, Newest };

class OnlineMonitor {
 public:
  OnlineMonitor(std::shared_ptr<const Program> program, Anchor anchor = Anchor::Start);
  // Push one sample (program.n_columns values in column order).  Returns rho(phi, 0) on
  // the samples so far (Anchor::Start).  `row` only labels errors (NanError.index).
  // A NaN error (checked on the sample before any state changes) leaves the monitor as
  // it was: the strong guarantee.  Any other failure (out of memory) leaves it unusable:
  // every push then throws std::logic_error until reset().
  double push(const double* sample, int64_t row = -1);
  void reset();
  bool broken() const { return broken_; }
  int64_t steps() const { return n_real_; }
  // Doubles held in node buffers and accumulators (for memory-bound tests).
  int64_t memory() const;
  // Node positions computed since the last reset: the work done (for complexity tests).
  int64_t work() const { return work_; }

 private:
  enum class Mode { Finite, Acc, Range };
  struct Buf {  // values of positions [base, base + size())
    int64_t base = 0;
    std::vector<double> v;
    int64_t off = 0;
    int64_t size() const { return static_cast<int64_t>(v.size()) - off; }
    int64_t end() const { return base + size(); }
    double at(int64_t pos) const { return v[off + (pos - base)]; }
    double* ptr(int64_t pos) { return v.data() + off + (pos - base); }
    const double* ptr(int64_t pos) const { return v.data() + off + (pos - base); }
    void cover(int64_t lo, int64_t hi);  // make [lo, hi] writable, keeping what is there
    void trim_before(int64_t pos);
    // Views with view[j] == value at origin + j (forward) or origin - j (reversed); the
    // pointer always points into the buffer.
    View<1, const double> fwd(int64_t origin) const { return {v.data() + off, base - origin}; }
    View<-1, const double> rev(int64_t origin) const { return {v.data() + off, origin - base}; }
  };
  struct Acc {  // running aggregates for the positions [L, U] of an Acc node
    std::vector<double> best, pmin;
    std::vector<uint8_t> has;
    int64_t consumed = -1;  // last settled child position folded in
  };

  void check_nan(int64_t row);  // throws NanError as step() would, changing nothing
  void step(int64_t row);
  void compute(int32_t k, int64_t lo, int64_t hi, int64_t row);
  void compute_acc(int32_t k, int64_t hi);
  void range(int32_t k, int64_t t, int64_t& lo, int64_t& hi) const;
  int64_t settled(int32_t k) const;  // last final position of node k at the current step
  void trim();

  std::shared_ptr<const Program> prog_;
  Anchor anchor_;
  std::vector<Mode> mode_;
  std::vector<int64_t> L_, U_, r_;  // demand: [L, U] (Start) or [t - r, ...] (Newest)
  std::vector<uint8_t> recursion_;  // Past-unbounded and SinceInf: resume from own value
  std::vector<uint8_t> expression_;  // arithmetic over signals (computed on every sample)
  std::vector<Buf> buf_;
  std::vector<Acc> acc_;
  std::vector<double> sample_, scratch_;
  std::vector<int64_t> lo_, hi_;  // range computed at this step
  std::vector<int64_t> scratch_keep_;
  std::vector<int32_t> checked_;  // expression nodes whose NaNs are errors, in order
  std::vector<double> checked_value_;  // their values on the current sample (by node)
  bool broken_ = false;
  int64_t t_ = -1, R_ = -1, n_real_ = 0, P_ = 0, E_ = 0, work_ = 0;
  MonoWedge wedge_;
};

}  // namespace stlrob
