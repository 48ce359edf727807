// Offline evaluation: the robustness signal, suffix and prefix of whole trajectories,
// one at a time or in batches across threads.
#pragma once

#include <cstdint>
#include <memory>
#include <mutex>
#include <vector>

#include "stlrob/kernels.hpp"
#include "stlrob/prefix.hpp"
#include "stlrob/program.hpp"
#include "stlrob/trace.hpp"

namespace stlrob {

enum class Output : int32_t { Signal = 0, Suffix = 1, Prefix = 2 };

// Evaluates a program on whole traces, keeping its buffers between calls.  Not
// thread-safe: use one Evaluator per thread.
class Evaluator {
 public:
  explicit Evaluator(std::shared_ptr<const Program> program);
  // rho(phi, t) on the whole trace for every t (out has trace.rows entries).
  void signal(const Trace& trace, double* out);
  // suffix[t] = rho(s_t..s_{T-1}, 0, phi) and prefix[t] = rho(s_0..s_t, 0, phi).
  void suffix(const Trace& trace, double* out);
  void prefix(const Trace& trace, double* out);
  void run(Output what, const Trace& trace, double* out);
  // Whether long traces are evaluated in cache-sized chunks (default; for tests).
  void set_chunking(bool on) { chunking_ = on; }

 private:
  // Where a chunk's unbounded scans restart (local index of their exact end) and from
  // what; and which value of each node the next chunk restarts from (grab[k]: local
  // index, -1 for none), stored into grabbed[k] as the node is computed.
  struct Carries {
    std::vector<int64_t> end;
    std::vector<double> value;
    std::vector<int64_t> grab;
    std::vector<double> grabbed;
  };
  // Chunks of chunk_ outputs: kChunk, or more for a longer lookahead (which stays at most
  // 1/8 of the chunk, else the overlap of chunks costs more than it saves).  A chunk of
  // the largest lookahead, 8 * 2048 samples, holds 128 KB per buffer: still in L2.
  static constexpr int64_t kChunk = 1024, kMaxLookahead = 2048;
  // Evaluate every node over the (padded) trace; returns the root's values.  With
  // root_out (only when there is no padding) the root is written there.  keep_all (for
  // fast_prefix): only the nodes it reads and their operands, each in its own buffer.  `resume`: the
  // unbounded scans restart at resume->end from resume->value (signal_chunked).
  const double* evaluate(const Trace& trace, double* root_out = nullptr, bool keep_all = false,
                         const Carries* resume = nullptr, Carries* grab = nullptr);
  // evaluate's body, and its copy compiled for AVX2 (simd.hpp): evaluate picks one.
  const double* evaluate_body(const Trace& trace, double* root_out, bool keep_all, const Carries* resume,
                              Carries* grab);
  const double* evaluate_avx2(const Trace& trace, double* root_out, bool keep_all, const Carries* resume,
                              Carries* grab);
  void signal_chunked(const Trace& trace, double* out);
  double* buffer(int32_t slot, int64_t size);  // uninitialized, reused between calls
  double* scratch(int32_t which, int64_t size);
  std::shared_ptr<const Program> prog_;
  std::shared_ptr<const Program> mirror_;  // for suffixes of formulas with past operators
  std::vector<std::unique_ptr<double[]>> buffers_;
  std::vector<int64_t> capacity_;
  std::unique_ptr<double[]> scratch_[2];
  int64_t scratch_cap_[2] = {0, 0};
  std::vector<int32_t> slot_, last_use_;
  std::vector<uint8_t> lazy_;
  std::vector<uint8_t> fuse_next_;  // a predicate computed inside the next node's pass
  std::vector<int32_t> own_slot_;
  std::unique_ptr<FastPrefix> fast_prefix_;  // null: the streaming monitor gives prefixes
  // keep_all (for fast_prefix): which nodes to compute, and which signals stay lazy.
  std::vector<uint8_t> prefix_need_, prefix_lazy_;
  std::vector<const double*> prefix_signals_;
  int64_t chunk_lookahead_ = -1;  // -1: whole-trace evaluation only
  int64_t chunk_ = kChunk;
  bool chunking_ = true;
  int32_t n_slots_ = 0;
  MonoWedge wedge_;
};

// A small pool of Evaluators shared by the callers of one program (thread-safe), so
// that repeated calls reuse warm buffers instead of faulting in fresh pages.
class EvaluatorPool {
 public:
  explicit EvaluatorPool(std::shared_ptr<const Program> program) : prog_(std::move(program)) {}
  std::unique_ptr<Evaluator> acquire();
  void release(std::unique_ptr<Evaluator> ev);

 private:
  std::shared_ptr<const Program> prog_;
  std::mutex mutex_;
  std::vector<std::unique_ptr<Evaluator>> free_;
};

// Batch evaluation: `rows` concatenated trajectories with `lengths` (summing to the row
// count); out gets one value per row (signal/suffix/prefix), on `threads` threads.
// Results are bit-identical to one-by-one evaluation.
void run_batch(std::shared_ptr<const Program> program, Output what, const Trace& rows,
               const std::vector<int64_t>& lengths, int threads, double* out);
// One robustness value per trajectory.
void robustness_batch(std::shared_ptr<const Program> program, const Trace& rows,
                      const std::vector<int64_t>& lengths, int threads, double* out);

}  // namespace stlrob
