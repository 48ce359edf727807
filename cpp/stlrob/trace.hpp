// What the evaluators read (a trajectory) and the error they raise on it (a NaN), shared
// by the offline evaluator, the online monitor and the prefix passes.
#pragma once

#include <cstdint>
#include <stdexcept>
#include <string>

namespace stlrob {

// A trajectory: `rows` samples of `cols` doubles, row-major and contiguous.
struct Trace {
  const double* data = nullptr;
  int64_t rows = 0;
  int64_t cols = 0;
};

// A NaN where a real value was required: in a signal (node is a Signal node) or produced
// by a predicate's arithmetic.  `index` is the sample index in the trajectory.
struct NanError : std::invalid_argument {
  NanError(int32_t node_, int64_t index_)
      : std::invalid_argument("NaN in node " + std::to_string(node_) + " at index " + std::to_string(index_)),
        node(node_), index(index_) {}
  int32_t node;
  int64_t index;
};

}  // namespace stlrob
