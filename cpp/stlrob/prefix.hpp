// Whole-trajectory prefixes without stepping the online monitor, for the common shape
// of specifications: at the top, Boolean connectives over future windows or untils at
// position 0 (G(...), F[0,w](...), ...), whose operands look only a bounded horizon
// ahead.  See docs/engine.md, "Prefixes in passes".
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <vector>

#include "stlrob/program.hpp"

namespace stlrob {

// Evaluates every node on rows [lo, hi) of the trace (as if it were the whole trace) and
// returns node k's values, indexed from lo.
using SliceEvaluator = std::function<std::vector<const double*>(int64_t lo, int64_t hi)>;

// prefix[t] for every t if the program has that shape (no past operators), else false.
bool fast_prefix(const Program& prog, const SliceEvaluator& evaluate, int64_t T, double* out);

// Whether fast_prefix applies to the program (decided once per program).
bool fast_prefix_applies(const Program& prog);

}  // namespace stlrob
