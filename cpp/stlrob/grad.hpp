// Exact (sub)gradients of the classical semantics: vector-Jacobian products.
//
// Under min/max semantics every output value is one node value at one position, down to
// a predicate's arithmetic on one sample (or a constant: rho_max, an empty window).  A
// forward pass over the whole (padded) trace records, with every node's values, where
// each min/max took its value (its provenance): the child and position a window's
// extremum came from (a monotone wedge of indices, O(1) amortized per element), which
// operand a pointwise min/max took, and which branch the until/since recursion took.  The
// backward pass walks the nodes root first and sends each gradient down that path;
// arithmetic is differentiated by the chain rule.  Ties: the earliest position wins in
// a window (and in the until recursion), the left operand in a pointwise min/max.
// Cost: O(T) per node for `signal` (and robustness); see docs/semantics.md#gradients
// for suffix and prefix.
#pragma once

#include <cstdint>
#include <memory>
#include <vector>

#include "stlrob/offline.hpp"
#include "stlrob/program.hpp"
#include "stlrob/trace.hpp"

namespace stlrob {

class Gradient {
 public:
  explicit Gradient(std::shared_ptr<const Program> program);
  // out (trace.rows x trace.cols, row-major) += sum_t g[t] * d output[t] / d trace.
  // A NaN anywhere in a used signal or made by a predicate throws NanError, whatever
  // options.check_nan says (a gradient through a NaN has no meaning).
  void vjp(Output what, const Trace& trace, const double* g, double* out);

 private:
  // Values and provenance of every node over the (padded) trace.
  void forward(const Trace& trace);
  // Adds g_root (M values over the padded range, consumed) down to the trace rows.
  void backward(const Trace& trace, double* out);
  // rho(phi, 0) of `trace`, times g0, into out (the trace's rows).
  void robustness_vjp(const Trace& trace, double g0, double* out);

  std::shared_ptr<const Program> prog_;
  int64_t M_ = 0, P_ = 0;                    // padded length, padding at the front
  std::vector<std::vector<double>> val_;     // node values over the padded range
  std::vector<std::vector<double>> grad_;    // their gradients
  std::vector<std::vector<int64_t>> src_;    // windows: position of the extremum, -1 empty
  std::vector<std::vector<uint8_t>> pick_;   // until/since: 0 p, 1 q, 2 the carried value
  std::vector<int64_t> wedge_;
};

// vjp of many episodes (concatenated rows with lengths, g one value per row), on
// `threads` threads; bit-identical to one-by-one calls.
void vjp_batch(std::shared_ptr<const Program> program, Output what, const Trace& rows,
               const std::vector<int64_t>& lengths, int threads, const double* g, double* out);

}  // namespace stlrob
