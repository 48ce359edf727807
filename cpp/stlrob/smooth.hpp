// The smooth semantics: min and max replaced by log-sum-exp at inverse temperature beta,
//
//   smax(a_1..a_k) = (1/beta) log sum_i exp(beta a_i),    smin(a) = -smax(-a),
//
// for & | (and -> <-> through their min/max form), the G F H O windows and the until /
// since recursions; docs/semantics.md#smooth-semantics defines every operator.  Values
// and gradients (vector-Jacobian products) over whole traces:
//
// * Windows: sliding sums of exp(beta (x_j - m)) with their maximum m, in blocks of the
//   window's width (van Herk / Gil-Werman: a running (max, sum) pair from each block's
//   start and one towards its end; a window is one pair of each, disjoint, so nothing is
//   ever subtracted and no prefix sum of exponentials is formed).  O(1) per element for
//   any width; an unbounded window is one block.  The gradient of a window output V_t
//   with respect to x_j is exp(+-beta (x_j - V_t)) (its softmax weight), so the
//   backward pass is the same sliding sum over the transposed window, of
//   g_t exp(-+beta V_t), with signed weights.
// * Until: u[j] = smin(p[j], smax(q[j], u[j+1])) from the window's end (u past the end
//   is -inf).  Unbounded: one recursion over the trace, O(1) per element; its gradient
//   runs the recursion backwards with the softmax weights of each step.  Bounded U[0,w]:
//   in exp space each step is a Moebius map, a 2x2 matrix with positive entries, and a
//   window's value is the product of its steps' matrices; the products slide over the
//   trace in the same blocks as the windows (a product from each block's start and one
//   towards its end), with the entries in the log domain: O(1) per element for any w,
//   and the gradient back through those products, O(1) per element too.
//
// Everything is kept per node over the whole (padded) trace, as in grad.hpp.
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <vector>

#include "stlrob/offline.hpp"
#include "stlrob/program.hpp"
#include "stlrob/trace.hpp"

namespace stlrob {

// A 2x2 matrix {a00, a01, a10, a11} over the semiring (smin, +): the bounded until's steps (smooth.cpp).
using SoftMat = std::array<double, 4>;

class Smooth {
 public:
  // program->options.beta must be > 0.
  explicit Smooth(std::shared_ptr<const Program> program);
  // signal / suffix / prefix (out: trace.rows values), as Evaluator::run.
  void run(Output what, const Trace& trace, double* out);
  // out (trace.rows x trace.cols) += sum_t g[t] * d output[t] / d trace.  A NaN in a used
  // signal or made by a predicate throws NanError, whatever options.check_nan says.
  void vjp(Output what, const Trace& trace, const double* g, double* out);

 private:
  void forward(const Trace& trace, bool check_nan);
  void backward(const Trace& trace, double* out);  // from grad_ of the root
  double robustness(const Trace& trace);
  void robustness_vjp(const Trace& trace, double g0, double* out);

  std::shared_ptr<const Program> prog_;
  double beta_;
  int64_t M_ = 0, P_ = 0;                   // padded length, padding at the front
  std::vector<std::vector<double>> val_;    // node values over the padded range
  std::vector<std::vector<double>> grad_;   // their gradients
  std::vector<std::vector<double>> wa_, wb_;  // unbounded until/since: softmax weights per step
  std::vector<std::vector<SoftMat>> pre_, suf_;  // bounded until/since: block prefix / suffix products
  std::vector<double> key_, wt_, m_, s_, gm_, gs_, hm_, hs_;  // scratch
  std::vector<SoftMat> steps_, pre_bar_, suf_bar_;            // scratch
};

// Batches, as run_batch / robustness_batch / vjp_batch (bit-identical to single calls).
void smooth_run_batch(std::shared_ptr<const Program> program, Output what, const Trace& rows,
                      const std::vector<int64_t>& lengths, int threads, double* out);
void smooth_robustness_batch(std::shared_ptr<const Program> program, const Trace& rows,
                             const std::vector<int64_t>& lengths, int threads, double* out);
void smooth_vjp_batch(std::shared_ptr<const Program> program, Output what, const Trace& rows,
                      const std::vector<int64_t>& lengths, int threads, const double* g, double* out);

}  // namespace stlrob
