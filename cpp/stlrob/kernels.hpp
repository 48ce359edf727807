// Window kernels over arrays: sliding min/max (Lemire's monotone wedge) and the
// unbounded until/since recursions.  Used by the offline evaluator on whole signals and
// by the online monitor on the short stretch of recent positions it recomputes.
//
// References: D. Lemire, "Streaming maximum-minimum filter using no more than three
// comparisons per element", Nordic Journal of Computing 13(4), 2006.  A. Donze,
// T. Ferrere, O. Maler, "Efficient robust monitoring for STL", CAV 2013.
#pragma once

#include <algorithm>
#include <cstdint>
#include <vector>

#include "stlrob/program.hpp"

namespace stlrob {

// A strided, shifted view of an array: view[k] is p[Dir * (k - off)].  Past windows are
// future windows on the time-reversed view (Dir = -1), so each kernel is written once;
// `off` lets a view start at index off without forming pointers outside the array.
template <int Dir, class T>
struct View {
  T* p;
  int64_t off = 0;
  T& operator[](int64_t k) const { return p[Dir * (k - off)]; }
};

template <Agg A>
inline bool at_least_as_good(double candidate, double incumbent) {
  return A == Agg::Max ? candidate >= incumbent : candidate <= incumbent;
}
template <Agg A>
inline double better(double x, double y) {
  return A == Agg::Max ? std::max(x, y) : std::min(x, y);
}

// The monotone wedge: candidate indices for the best value of a sliding window whose
// ends only move one way.  Elements enter at the back and expire from the front; values
// along the wedge get strictly better towards the front, so front() is the window's
// best.  Each index enters and leaves once: O(1) amortized per element regardless of
// the window width.  Storage is a ring of power-of-two capacity.
class MonoWedge {
 public:
  explicit MonoWedge(int64_t max_live = 16) { reserve(max_live); }
  void reserve(int64_t max_live) {
    int64_t cap = 16;
    while (cap < max_live + 1) cap <<= 1;
    idx_.assign(cap, 0);
    val_.assign(cap, 0.0);
    mask_ = cap - 1;
    head_ = tail_ = 0;
  }
  void clear() { head_ = tail_ = 0; }
  bool empty() const { return head_ == tail_; }
  int64_t size() const { return tail_ - head_; }
  template <Agg A>
  void push(int64_t index, double value) {
    while (!empty() && at_least_as_good<A>(value, val_[(tail_ - 1) & mask_])) --tail_;
    if (size() == mask_) grow();
    idx_[tail_ & mask_] = index;
    val_[tail_ & mask_] = value;
    ++tail_;
  }
  // Drop front elements whose index fails `keep` (indices enter in monotone order).
  template <class Keep>
  void pop_front_while_not(Keep keep) {
    while (!empty() && !keep(idx_[head_ & mask_])) ++head_;
  }
  double front() const { return val_[head_ & mask_]; }
  int64_t front_index() const { return idx_[head_ & mask_]; }

 private:
  void grow() {
    std::vector<int64_t> idx(2 * (mask_ + 1));
    std::vector<double> val(2 * (mask_ + 1));
    for (int64_t k = head_; k < tail_; ++k) {
      idx[k - head_] = idx_[k & mask_];
      val[k - head_] = val_[k & mask_];
    }
    tail_ -= head_;
    head_ = 0;
    idx_.swap(idx);
    val_.swap(val);
    mask_ = static_cast<int64_t>(idx_.size()) - 1;
  }
  std::vector<int64_t> idx_;
  std::vector<double> val_;
  int64_t mask_ = 0, head_ = 0, tail_ = 0;
};

// The running aggregate from the end: acc = agg(acc, x[i + a]) and out[i] = acc for i
// from n - 1 down to 0; returns the final acc.  A plain loop is one chain of dependent
// operations (latency-bound), so a long range is cut into kLanes segments scanned side by
// side, after which each segment takes the aggregate of the segments after it.  On ties
// the value met first is kept, as in the plain loop, so the result is the same bit for
// bit (signed zeros included).
template <Agg A, class In, class Out>
double running_scan(In x, int64_t a, Out out, int64_t n, double acc) {
  constexpr int64_t kLanes = 8;
  const int64_t len = n / kLanes;
  int64_t i = n - 1;
  if (len < 16) {
    for (; i >= 0; --i) out[i] = acc = better<A>(acc, x[i + a]);
    return acc;
  }
  for (; i >= kLanes * len; --i) out[i] = acc = better<A>(acc, x[i + a]);  // the last n % kLanes
  double lane[kLanes];
  for (int64_t s = 0; s < kLanes; ++s) out[s * len + len - 1] = lane[s] = x[s * len + len - 1 + a];
  for (int64_t k = len - 2; k >= 0; --k)
    for (int64_t s = 0; s < kLanes; ++s) out[s * len + k] = lane[s] = better<A>(lane[s], x[s * len + k + a]);
  for (int64_t s = kLanes - 1; s >= 0; --s) {  // lane[s]: the aggregate of segment s
    const double later = acc;
    for (int64_t k = s * len; k < (s + 1) * len; ++k) out[k] = better<A>(later, out[k]);
    acc = better<A>(later, lane[s]);
  }
  return acc;
}

// out[i - i0] = agg of x[j] over the window [i+a, i+b] cut at `cut` (the last valid
// index), for i in [i0, i1].  b == kInf is unbounded.  An empty window (i+a > cut) gives
// `empty` in clip mode and x[cut] in pad mode.  Requires i0 + a >= 0 (all read indices
// are valid) and, for the view, that x[cut] is readable.
template <Agg A, class In, class Out>
void window_kernel(In x, int64_t cut, int64_t i0, int64_t i1, int64_t a, int64_t b, Boundary boundary,
                   double empty, Out out, MonoWedge& wedge) {
  if (i1 < i0) return;
  int64_t i = i1;
  if (i + a > cut) {  // windows past the cut: empty (clip) or the last value (pad)
    const double on_empty = boundary == Boundary::Pad ? x[cut] : empty;
    for (; i >= i0 && i + a > cut; --i) out[i - i0] = on_empty;
  }
  if (i < i0) return;
  if (b == kInf) {  // a running aggregate, scanned backwards from the cut
    double acc = x[cut];
    for (int64_t j = cut - 1; j > i + a; --j) acc = better<A>(acc, x[j]);
    running_scan<A>(x, i0 + a, out, i - i0 + 1, acc);
    return;
  }
  if (a == b) {  // a shift
    for (; i >= i0; --i) out[i - i0] = x[i + a];
    return;
  }
  wedge.clear();
  for (int64_t j = std::min(i + b, cut); j > i + a; --j) wedge.push<A>(j, x[j]);
  for (; i >= i0; --i) {
    wedge.push<A>(i + a, x[i + a]);
    const int64_t last = i + b;
    wedge.pop_front_while_not([last](int64_t j) { return j <= last; });
    out[i - i0] = wedge.front();
  }
}

// out[i] = agg of base[i .. i + W - 1] for i in [0, n): one pass, the window unrolled
// (W is small), folded from its first element on.
template <Agg A, int W>
void narrow_window(const double* base, int64_t n, double* out) {
  for (int64_t i = 0; i < n; ++i) {
    double m = base[i];
    for (int j = 1; j < W; ++j) m = better<A>(m, base[i + j]);
    out[i] = m;
  }
}

// van Herk / Gil-Werman scans over blocks of w: g[j] is the aggregate from j's block
// start to j, h[j] the one from j to its block end.  Each scan is a chain of dependent
// operations, so kSide blocks are scanned side by side (the chains overlap) with the
// running values in registers; the last blocks go through running_scan.
template <Agg A>
void block_scans(const double* x, int64_t n, int64_t w, double* g, double* h) {
  constexpr int64_t kSide = 4;
  int64_t blk = 0;
  for (; blk + kSide * w <= n; blk += kSide * w) {
    double gs[kSide], hs[kSide];
    for (int64_t s = 0; s < kSide; ++s) {
      const int64_t b0 = blk + s * w, e0 = b0 + w - 1;
      g[b0] = gs[s] = x[b0];
      h[e0] = hs[s] = x[e0];
    }
    for (int64_t j = 1; j < w; ++j)
      for (int64_t s = 0; s < kSide; ++s) {
        const int64_t b0 = blk + s * w, e0 = b0 + w - 1;
        g[b0 + j] = gs[s] = better<A>(gs[s], x[b0 + j]);
        h[e0 - j] = hs[s] = better<A>(hs[s], x[e0 - j]);
      }
  }
  for (; blk < n; blk += w) {  // the last blocks (all of them when 4 w > n): one at a time
    const int64_t end = std::min(blk + w, n);
    running_scan<A>(View<-1, const double>{x + end - 1}, 0, View<-1, double>{g + end - 1}, end - blk, x[blk]);
    running_scan<A>(x + blk, 0, h + blk, end - blk, x[end - 1]);
  }
}

// Sliding min/max over a whole array, branch-free (van Herk 1992; Gil and Werman
// 1993): with blocks of the window's width w and the scans g, h of block_scans, any
// window [j, j+w-1] is agg(h[j], g[j+w-1]) -- three operations per element whatever w
// is.  Faster than the wedge on unpredictable data (no branches); the online monitor
// keeps the wedge.
//
// Computes out[i] = agg of x over [i+a, i+b] (future, Dir = +1) or [i-b, i-a] (past,
// Dir = -1) cut to [0, n-1], for i in [0, n-1]; an empty window gives `empty` (clip) or
// the edge value (pad).  g and h are scratch arrays of n elements.
template <Agg A>
void sliding_window(const double* x, int64_t n, int64_t a, int64_t b, int Dir, Boundary boundary, double empty,
                    double* out, double* g, double* h) {
  const int64_t w = b - a + 1;
  if (w <= 8 && n > 2 * b + 2) {
    // Narrow windows: one pass with the window unrolled beats three passes; the ends
    // (cut windows) go through the general path below.
    const int64_t lo = Dir > 0 ? 0 : b, hi = Dir > 0 ? n - 1 - b : n - 1;  // uncut outputs
    const double* base = x + lo + (Dir > 0 ? a : -b);  // the first window's first element
    switch (w) {
      case 2: narrow_window<A, 2>(base, hi - lo + 1, out + lo); break;
      case 3: narrow_window<A, 3>(base, hi - lo + 1, out + lo); break;
      case 4: narrow_window<A, 4>(base, hi - lo + 1, out + lo); break;
      case 5: narrow_window<A, 5>(base, hi - lo + 1, out + lo); break;
      case 6: narrow_window<A, 6>(base, hi - lo + 1, out + lo); break;
      case 7: narrow_window<A, 7>(base, hi - lo + 1, out + lo); break;
      default: narrow_window<A, 8>(base, hi - lo + 1, out + lo);
    }
    // Cut windows at the two ends (at most b of them on each side), directly.
    for (int side = 0; side < 2; ++side) {
      const int64_t i0 = side == 0 ? 0 : hi + 1, i1 = side == 0 ? lo - 1 : n - 1;
      for (int64_t i = i0; i <= i1; ++i) {
        int64_t s = Dir > 0 ? i + a : i - b, e = Dir > 0 ? i + b : i - a;
        s = std::max<int64_t>(s, 0);
        e = std::min<int64_t>(e, n - 1);
        if (s > e) {
          out[i] = boundary == Boundary::Pad ? (Dir > 0 ? x[n - 1] : x[0]) : empty;
          continue;
        }
        double m = x[s];
        for (int64_t j = s + 1; j <= e; ++j) m = better<A>(m, x[j]);
        out[i] = m;
      }
    }
    return;
  }
  block_scans<A>(x, n, w, g, h);
  if (Dir > 0) {  // out[i] = the window starting at i + a
    const int64_t full = std::max<int64_t>(0, std::min(n, n - w + 1 - a));  // i + b <= n - 1
    for (int64_t i = 0; i < full; ++i) out[i] = better<A>(h[i + a], g[i + b]);
    // The others end at n - 1: inside the last block, h alone.
    const int64_t last_block = (n - 1) / w * w;
    for (int64_t i = full; i < n; ++i) {
      const int64_t j = i + a;
      if (j > n - 1) out[i] = boundary == Boundary::Pad ? x[n - 1] : empty;
      else out[i] = j >= last_block ? h[j] : better<A>(h[j], g[n - 1]);
    }
  } else {  // out[i] = the window starting at i - b
    const int64_t head = std::min(n, b);  // i - b < 0: cut at the start, inside the first block
    for (int64_t i = 0; i < head; ++i) {
      if (i - a < 0) out[i] = boundary == Boundary::Pad ? x[0] : empty;
      else out[i] = g[std::min(i - a, n - 1)];
    }
    for (int64_t i = head; i < n; ++i) out[i] = better<A>(h[i - b], g[i - a]);
  }
}

// The unbounded until p U q over positions [i0, i1] with windows cut at `cut`:
//   u[j] = max_{j' in [j, cut]} min(q[j'], min p[j..j'])                       (nonstrict)
//   u[j] = max_{j' in [j, cut]} min(q[j'], min p[j..j'-1]), q[j] alone at j' = j (strict)
// by the backward recursion u[j] = min(p[j], max(q[j], u[j+1])) (nonstrict) or
// u[j] = max(q[j], min(p[j], u[j+1])) (strict).  `carry` is u[i1+1] when i1 < cut (the
// recursion resumes there); in pad mode u[cut] is the value of the infinite constant
// tail, which is min(p, q) resp. q at the cut.  Since is the same on the reversed view.
// (The strict form's capped term min(q[j], rho_max) is added by the compiler.)
template <class In, class Out>
void until_kernel(In p, In q, int64_t cut, int64_t i0, int64_t i1, bool strict, double carry, Out out) {
  if (i1 < i0) return;
  double u = carry;
  int64_t j = i1;
  if (i1 == cut) {
    u = strict ? q[cut] : std::min(q[cut], p[cut]);
    out[cut - i0] = u;
    --j;
  }
  if (!strict) {
    for (; j >= i0; --j) {
      u = std::min(p[j], std::max(q[j], u));
      out[j - i0] = u;
    }
  } else {
    for (; j >= i0; --j) {
      u = std::max(q[j], std::min(p[j], u));
      out[j - i0] = u;
    }
  }
}

}  // namespace stlrob
