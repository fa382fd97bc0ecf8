// The Kabsch point loops (kabsch.h) run over N items at once on the CPU, item l in lane l of
// Lanes<N, W> (lanes.h), for the launcher's blocks of items with the same P.
//
// Why: one item's loops are chains of scalar double operations on interleaved coordinates,
// which gcc vectorises poorly; across items every operation is the same, so a lane vector
// does N items' work per instruction (docs/cpu.md has the measurements). Each lane runs the
// scalar code's operations in the scalar code's order, and the lanes never contract into
// fused multiply-adds (setup.py), so a lane's results are bit-identical to kabsch_moments and
// kabsch_backward_points on that item alone: the GPU (scalar per item), the CPU and the
// reference agree exactly as before.
//
// Items holding a zero weight (masks, points.h) take the scalar masked loops: the lanes run
// the plain loops only.
#pragma once

#if !defined(__CUDACC__) && !defined(__HIPCC__)

#include <cstdint>
#include <type_traits>
#include <utility>

#include "kabsch.h"
#include "lanes.h"
#include "layout.h"

namespace procrustes {
namespace core {

// Element i of every lane's row, as doubles.
template <int N, int W, typename scalar_t>
PROCRUSTES_HD Lanes<N, W> load_lanes(const scalar_t* const (&rows)[N], int64_t i) {
  return gather_lanes<N, W>([&](int l) { return static_cast<double>(rows[l][i]); });
}

// Element i of every lane's row := lane l of v, rounded to scalar_t as the scalar code does.
template <int N, int W, typename scalar_t>
PROCRUSTES_HD void store_lanes(scalar_t* const (&rows)[N], int64_t i, const Lanes<N, W>& v) {
  [&]<int... l>(std::integer_sequence<int, l...>) {
    ((rows[l][i] = static_cast<scalar_t>(v[l])), ...);
  }(std::make_integer_sequence<int, N>{});
}

// Elements e, ..., e + 3 of every lane's row (all four inside the row): v[j] = element e + j.
// In the AVX2 build four float rows are one 4x4 transpose of four loads, instead of sixteen
// scalar loads and inserts; the values are the same.
template <int N, int W, typename scalar_t>
PROCRUSTES_HD void load_quad(const scalar_t* const (&rows)[N], int64_t e, Lanes<N, W>* v) {
#if defined(PROCRUSTES_LANES_AVX)
  if constexpr (W == 4 && std::is_same_v<scalar_t, float>) {
    PROCRUSTES_EACH_PIECE((Lanes<N, W>::kPieces), k, {
      __m128 r0 = _mm_loadu_ps(rows[4 * k] + e), r1 = _mm_loadu_ps(rows[4 * k + 1] + e),
             r2 = _mm_loadu_ps(rows[4 * k + 2] + e), r3 = _mm_loadu_ps(rows[4 * k + 3] + e);
      _MM_TRANSPOSE4_PS(r0, r1, r2, r3);
      v[0].p[k] = _mm256_cvtps_pd(r0), v[1].p[k] = _mm256_cvtps_pd(r1);
      v[2].p[k] = _mm256_cvtps_pd(r2), v[3].p[k] = _mm256_cvtps_pd(r3);
    });
    return;
  }
#endif
  for (int j = 0; j < 4; ++j) v[j] = load_lanes<N, W>(rows, e + j);
}

// Elements e, ..., e + 3 of every lane's row := v[0], ..., v[3], rounded as store_lanes does
// (cvtpd2ps rounds to nearest as the scalar conversion).
template <int N, int W, typename scalar_t>
PROCRUSTES_HD void store_quad(scalar_t* const (&rows)[N], int64_t e, const Lanes<N, W>* v) {
#if defined(PROCRUSTES_LANES_AVX)
  if constexpr (W == 4 && std::is_same_v<scalar_t, float>) {
    PROCRUSTES_EACH_PIECE((Lanes<N, W>::kPieces), k, {
      __m128 r0 = _mm256_cvtpd_ps(v[0].p[k]), r1 = _mm256_cvtpd_ps(v[1].p[k]), r2 = _mm256_cvtpd_ps(v[2].p[k]),
             r3 = _mm256_cvtpd_ps(v[3].p[k]);
      _MM_TRANSPOSE4_PS(r0, r1, r2, r3);
      _mm_storeu_ps(rows[4 * k] + e, r0), _mm_storeu_ps(rows[4 * k + 1] + e, r1);
      _mm_storeu_ps(rows[4 * k + 2] + e, r2), _mm_storeu_ps(rows[4 * k + 3] + e, r3);
    });
    return;
  }
#endif
  for (int j = 0; j < 4; ++j) store_lanes<N, W>(rows, e + j, v[j]);
}

// Calls point(p, x0, x1, x2, y0, y1, y2, w) for p = 0, ..., P - 1 in order, with the lanes' points
// p of X and Y (and their weights with kWeighted, else w is unused): four points at a time by
// load_quad, the rest one by one.
template <int N, int W, bool kWeighted, typename scalar_t, typename F>
PROCRUSTES_HD void for_each_point_lanes(const scalar_t* const (&X)[N], const scalar_t* const (&Y)[N],
                                        const scalar_t* const (&w)[N], int64_t P, const F& point) {
  typedef Lanes<N, W> L;
  int64_t p = 0;
  for (; p + 4 <= P; p += 4) {
    L x[12], y[12];
    L wq[4] = {L(1.0), L(1.0), L(1.0), L(1.0)};  // unused without weights
    for (int q = 0; q < 3; ++q) {
      load_quad<N, W>(X, 3 * p + 4 * q, x + 4 * q);
      load_quad<N, W>(Y, 3 * p + 4 * q, y + 4 * q);
    }
    if constexpr (kWeighted) load_quad<N, W>(w, p, wq);
    for (int j = 0; j < 4; ++j)
      point(p + j, x[3 * j], x[3 * j + 1], x[3 * j + 2], y[3 * j], y[3 * j + 1], y[3 * j + 2], wq[j]);
  }
  for (; p < P; ++p) {
    L wp(1.0);
    if constexpr (kWeighted) wp = load_lanes<N, W>(w, p);
    point(p, load_lanes<N, W>(X, 3 * p), load_lanes<N, W>(X, 3 * p + 1), load_lanes<N, W>(X, 3 * p + 2),
          load_lanes<N, W>(Y, 3 * p), load_lanes<N, W>(Y, 3 * p + 1), load_lanes<N, W>(Y, 3 * p + 2), wp);
  }
}

// kabsch_moments of N items: X[l], Y[l] (and w[l] with kWeighted) are item l's rows. Lanes may
// repeat an item (padding): each lane is computed on its own.
template <int N, int W, bool kWeighted, typename scalar_t>
PROCRUSTES_HD void kabsch_moments_lanes(const scalar_t* const (&X)[N], const scalar_t* const (&Y)[N],
                                        const scalar_t* const (&w)[N], int64_t P, KabschMoments (&out)[N]) {
  typedef Lanes<N, W> L;
  const L zero(0.0), one(1.0);
  // First pass (kabsch_sums<false>): W and the weighted sums.
  L Wsum(0.0), sx0(0.0), sx1(0.0), sx2(0.0), sy0(0.0), sy1(0.0), sy2(0.0);
  LaneMask<N, W> negative{}, has_zero{};
  for_each_point_lanes<N, W, kWeighted>(X, Y, w, P, [&](int64_t, L x0, L x1, L x2, L y0, L y1, L y2, L wp) {
    if constexpr (kWeighted) {
      negative = negative || wp < zero;
      has_zero = has_zero || wp == zero;
      Wsum += wp;
      sx0 += wp * x0, sx1 += wp * x1, sx2 += wp * x2;
      sy0 += wp * y0, sy1 += wp * y1, sy2 += wp * y2;
    } else {  // w_p = 1, and 1 * x is x exactly
      Wsum += one;
      sx0 += x0, sx1 += x1, sx2 += x2;
      sy0 += y0, sy1 += y1, sy2 += y2;
    }
  });
  // Second pass (kabsch_centred<false>).
  const L inv_W = select(Wsum > zero, one / Wsum, zero);
  const L mx0 = sx0 * inv_W, mx1 = sx1 * inv_W, mx2 = sx2 * inv_W;
  const L my0 = sy0 * inv_W, my1 = sy1 * inv_W, my2 = sy2 * inv_W;
  L c00(0.0), c01(0.0), c02(0.0), c10(0.0), c11(0.0), c12(0.0), c20(0.0), c21(0.0), c22(0.0), var(0.0);
  for_each_point_lanes<N, W, kWeighted>(X, Y, w, P, [&](int64_t, L x0, L x1, L x2, L y0, L y1, L y2, L wp) {
    x0 = x0 - mx0, x1 = x1 - mx1, x2 = x2 - mx2;
    y0 = y0 - my0, y1 = y1 - my1, y2 = y2 - my2;
    L sq = x0 * x0 + x1 * x1 + x2 * x2;
    if constexpr (kWeighted) {
      y0 = wp * y0, y1 = wp * y1, y2 = wp * y2;
      sq = wp * sq;
    }
    c00 += y0 * x0, c01 += y0 * x1, c02 += y0 * x2;
    c10 += y1 * x0, c11 += y1 * x1, c12 += y1 * x2;
    c20 += y2 * x0, c21 += y2 * x1, c22 += y2 * x2;
    var += sq;
  });
  for (int l = 0; l < N; ++l) {
    KabschSums sums;
    sums.W = Wsum[l];
    sums.negative = lane_set(negative, l), sums.zero = lane_set(has_zero, l);
    if (sums.zero) {  // the masked loops, on this item alone
      out[l] = kabsch_moments(X[l], Y[l], w[l], P);
      continue;
    }
    out[l] = kabsch_moments_of(sums, {mx0[l], mx1[l], mx2[l], my0[l], my1[l], my2[l], c00[l], c01[l], c02[l],
                                      c10[l], c11[l], c12[l], c20[l], c21[l], c22[l], var[l]});
  }
}

// One group's rows in the backward's buffers: item l's points, weights (null without), the
// cotangents of R, t, s, the outputs R and s, its saved factors (layout.h), and its gradients.
template <int N, typename scalar_t>
struct KabschBackwardRows {
  const scalar_t* X[N];
  const scalar_t* Y[N];
  const scalar_t* w[N];
  const scalar_t* grad_R[N];
  const scalar_t* grad_t[N];
  const scalar_t* grad_s[N];
  const scalar_t* R[N];
  const scalar_t* s[N];
  const double* factors[N];
  scalar_t* grad_X[N];
  scalar_t* grad_Y[N];
  scalar_t* grad_w[N];
};

// The backward of N items without zero weights: kabsch_point_gradients_of and then
// kabsch_backward_points<false, kWeighted>, both in the lanes. grad_w is written only with
// kWeighted.
template <int N, int W, bool kWeighted, typename scalar_t>
PROCRUSTES_HD void kabsch_backward_lanes(const KabschBackwardRows<N, scalar_t>& rows, int64_t P, bool with_scale) {
  typedef Lanes<N, W> L;
  KabschBackwardInputsOf<L> in;
  KabschFactors::load_backward_inputs<L>(
      [&](int buffer, int k) {
        return gather_lanes<N, W>([&](int l) {
          switch (buffer) {
            case KabschFactors::kGradR: return static_cast<double>(rows.grad_R[l][k]);
            case KabschFactors::kGradT: return static_cast<double>(rows.grad_t[l][k]);
            case KabschFactors::kGradS: return static_cast<double>(rows.grad_s[l][k]);
            case KabschFactors::kR: return static_cast<double>(rows.R[l][k]);
            case KabschFactors::kS: return static_cast<double>(rows.s[l][k]);
            default: return rows.factors[l][k];
          }
        });
      },
      in);
  KabschPointGradientsOf<L> c;
  kabsch_point_gradients_of(in, with_scale, c);
  const auto& X = rows.X;
  const auto& Y = rows.Y;
  const auto& w = rows.w;
  const auto& grad_X = rows.grad_X;
  const auto& grad_Y = rows.grad_Y;
  const auto& grad_w = rows.grad_w;
  // One point's gradients (kabsch_point_backward) from its coordinates.
  const auto point = [&](L x0, L x1, L x2, L y0, L y1, L y2, L wp, L(&o)[7]) {
    kabsch_point_backward<kWeighted>(c, x0 - c.mx0, x1 - c.mx1, x2 - c.mx2, y0 - c.my0, y1 - c.my1, y2 - c.my2, wp, o);
  };
  int64_t p = 0;
  for (; p + 4 <= P; p += 4) {  // four points at a time: quad loads and stores
    L x[12], y[12], dx[12], dy[12], dw[4];
    L wq[4] = {L(1.0), L(1.0), L(1.0), L(1.0)};  // unused without weights
    for (int q = 0; q < 3; ++q) {
      load_quad<N, W>(X, 3 * p + 4 * q, x + 4 * q);
      load_quad<N, W>(Y, 3 * p + 4 * q, y + 4 * q);
    }
    if constexpr (kWeighted) load_quad<N, W>(w, p, wq);
    for (int j = 0; j < 4; ++j) {
      L o[7];
      point(x[3 * j], x[3 * j + 1], x[3 * j + 2], y[3 * j], y[3 * j + 1], y[3 * j + 2], wq[j], o);
      for (int k = 0; k < 3; ++k) dx[3 * j + k] = o[k], dy[3 * j + k] = o[3 + k];
      dw[j] = o[6];
    }
    for (int q = 0; q < 3; ++q) {
      store_quad<N, W>(grad_X, 3 * p + 4 * q, dx + 4 * q);
      store_quad<N, W>(grad_Y, 3 * p + 4 * q, dy + 4 * q);
    }
    if constexpr (kWeighted) store_quad<N, W>(grad_w, p, dw);
  }
  for (; p < P; ++p) {
    L wp(1.0), o[7];
    if constexpr (kWeighted) wp = load_lanes<N, W>(w, p);
    point(load_lanes<N, W>(X, 3 * p), load_lanes<N, W>(X, 3 * p + 1), load_lanes<N, W>(X, 3 * p + 2),
          load_lanes<N, W>(Y, 3 * p), load_lanes<N, W>(Y, 3 * p + 1), load_lanes<N, W>(Y, 3 * p + 2), wp, o);
    for (int k = 0; k < 3; ++k) {
      store_lanes<N, W>(grad_X, 3 * p + k, o[k]);
      store_lanes<N, W>(grad_Y, 3 * p + k, o[3 + k]);
    }
    if constexpr (kWeighted) store_lanes<N, W>(grad_w, p, o[6]);
  }
}

// The lane kernels of other instruction sets, for groups of four float items: index
// [kWeighted]. csrc/ops/cpu/kabsch_avx2.cpp sets them where the CPU has AVX2 (and
// PROCRUSTES_CPU_SIMD is not "sse2"); else they stay null and the launcher runs the scalar
// loops, which gcc vectorises within an item well enough for SSE2 (docs/cpu.md). Pointers, so
// that no baseline code is ever compiled for AVX2 (polar3.h has the same arrangement).
constexpr int kKabschGroup = 4;  // items per group of the lane kernels
struct KabschLaneKernels {
  static constexpr int G = kKabschGroup;
  void (*moments4f[2])(const float* const (&X)[G], const float* const (&Y)[G], const float* const (&w)[G], int64_t P,
                       KabschMoments (&out)[G]) = {nullptr, nullptr};
  void (*backward4f[2])(const KabschBackwardRows<G, float>& rows, int64_t P, bool with_scale) = {nullptr, nullptr};
};
inline KabschLaneKernels kabsch_lane_kernels;

}  // namespace core
}  // namespace procrustes

#endif  // !__CUDACC__
