// Shared pieces of the moomins CPU rasterizer: constants of the contract, the packed per-surfel
// layout, a portable vectorisable exp, and the one pair evaluation that forward and backward share.
//
// Plain C++17 with OpenMP pragmas only (no intrinsics, no torch headers): the compiler vectorises
// the 16-pixel tile rows on x86-64 and aarch64 alike, and the library builds in seconds.
#pragma once

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <cmath>

#if defined(__GNUC__) || defined(__clang__)
#define MR_INLINE inline __attribute__((always_inline))
#define MR_RESTRICT __restrict__
#define MR_PREFETCH(p) __builtin_prefetch(p)
#define MR_PREFETCH_W(p) __builtin_prefetch(p, 1)
#else
#define MR_INLINE inline
#define MR_RESTRICT
#define MR_PREFETCH(p) ((void)(p))
#define MR_PREFETCH_W(p) ((void)(p))
#endif

namespace mr {

// A tile is TILE x TILE pixels; one tile row (TILE lanes) is one SIMD loop.
constexpr int TILE = 16;
constexpr int TILE_PIX = TILE * TILE;

// Constants of the contract (moomins/rasterizers/base.py).
constexpr float ALPHA_MIN = 1.0f / 255.0f;
constexpr float ALPHA_MAX = 0.99f;
constexpr float T_STOP = 1e-4f;
constexpr float PARALLEL_RATIO = 1e4f;
constexpr float MEDIAN_T = 0.5f;
constexpr float LOWPASS = 2.0f;

// Packed per-surfel record, in compositing order (index s = position in the sorted visible list).
// The homogeneous planes of pixel (x, y) are h_u = x T_w - T_u and h_v = y T_w - T_v. Written
// relative to the projected centre c (dx = x - c_x, dy = y - c_y) their cross product expands to
//   q = h_u x h_v = dx A + dy B + C,  A = T_w x H_v, B = H_u x T_w, C = H_u x H_v,
// with H_u = c_x T_w - T_u and H_v = c_y T_w - T_v (the planes through the centre), computed in
// double during the projection. Centre-relative matters: in image coordinates the three terms
// x A, y B, C are ~1000x larger than q near the surfel and cancel, costing float32 ~3 digits.
// A, B, C carry a per-surfel scale k that keeps |q| = O(1) (u, v are ratios of q's components).
enum : int {
  P_A = 0,      // 3: k A = k (T_w x H_v)  (= k T_v x T_w)
  P_B = 3,      // 3: k B = k (H_u x T_w)  (= k T_w x T_u)
  P_C = 6,      // 3: k C = k (H_u x H_v)
  P_TW = 9,     // 3: T_w (depth of (u, v) is u T_w.x + v T_w.y + T_w.z)
  P_CX = 12,    // projected centre, pixels
  P_CY = 13,
  P_O = 14,     // opacity
  P_CUT = 15,   // rho cut 2 ln(255 o), widened a hair: a pre-test before the exact alpha test
  P_INVZC = 16, // 1 / T_w.z, the inverse centre depth (depth where the low-pass filter wins)
  // 17: unused (the scale k is read from the plan by the projection backward only)
  P_N = 18,     // 3: camera-facing normal
  P_BOX = 21,   // 4: footprint box x0, y0, x1, y1 (exclusive), as floats (exact below 2^24)
  P_F = 25,     // D: features
};
// Records are whole 64-byte lines (and the array 64-byte aligned): tiles visit surfels in depth
// order, i.e. at random, so each record should cost as few cache lines as possible.
inline int packed_stride(int D) { return (P_F + D + 15) / 16 * 16; }
// Entries ahead in a tile list whose records are prefetched (the visits are random in memory).
constexpr int PREFETCH_AHEAD = 6;

MR_INLINE void prefetch_record(const float* record) {
  MR_PREFETCH(record);
  MR_PREFETCH(record + 16);
}

struct Box {
  int x0, y0, x1, y1;
};

MR_INLINE Box record_box(const float* ps) {
  return {(int)ps[P_BOX], (int)ps[P_BOX + 1], (int)ps[P_BOX + 2], (int)ps[P_BOX + 3]};
}

// Per-entry gradient partials of the backward pass (one entry = one surfel in one tile).
enum : int {
  G_A = 0, G_B = 3, G_C = 6,  // dL/d(kA), dL/d(kB), dL/d(kC): sums of dx dq, dy dq, dq
  G_TW = 9,                   // 3: direct dL/dT_w through the intersection depth
  G_CX = 12, G_CY = 13,       // dL/dcentre through the low-pass rho_2d
  G_O = 14,                   // dL/dopacity
  G_N = 15,                   // 3: dL/dnormal
  G_F = 18,                   // D: dL/dfeatures
};
inline int grad_stride(int D) { return G_F + D; }

// Per-pixel state the forward pass leaves for the backward pass.
enum : int { SF_T = 0, SF_ALPHA = 1, SF_DEPTH = 2, SF_B1 = 3, SF_B2 = 4, SF_COUNT = 5 };
enum : int { SI_LAST = 0, SI_MEDIAN = 1, SI_COUNT = 2 };

struct Frame {
  int width, height, tiles_x, tiles_y, D;
  float near_plane, far_plane;
  float m_coef;  // far / (far - near): m = m_coef (1 - near / z)
  double near_plane_d, far_plane_d;
};

MR_INLINE Frame make_frame(int width, int height, int D, double near_plane, double far_plane) {
  Frame f;
  f.width = width;
  f.height = height;
  f.tiles_x = (width + TILE - 1) / TILE;
  f.tiles_y = (height + TILE - 1) / TILE;
  f.D = D;
  f.near_plane = (float)near_plane;
  f.far_plane = (float)far_plane;
  f.m_coef = (float)(far_plane / (far_plane - near_plane));
  f.near_plane_d = near_plane;
  f.far_plane_d = far_plane;
  return f;
}

// exp(x) for x <= 0, to about 2 ulp, in a form every compiler vectorises (no libm call, so the
// result is also the same bit pattern whatever libm or libmvec the machine has). Clamped at -60:
// lanes far outside a footprint would otherwise produce denormals (o exp(-87) < FLT_MIN), and
// each denormal operation costs x86 a ~100-cycle microcode assist; exp(-60) o is still far
// below 1/255, so no result changes.
MR_INLINE float exp_nonpositive(float x) {
  x = x < -60.0f ? -60.0f : (x > 0.0f ? 0.0f : x);
  const float n = std::floor(x * 1.44269504088896341f + 0.5f);
  // Cody-Waite reduction: r = x - n ln2, |r| <= ln2 / 2.
  float r = x - n * 0.693145751953125f;
  r = r - n * 1.42860682030941723e-6f;
  // Taylor series to r^7: truncation error below 3e-9 on |r| <= 0.347.
  float p = 1.98412698412698413e-4f;
  p = p * r + 1.38888888888888889e-3f;
  p = p * r + 8.33333333333333333e-3f;
  p = p * r + 4.16666666666666667e-2f;
  p = p * r + 1.66666666666666667e-1f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  const int32_t bits = ((int32_t)n + 127) << 23;  // 2^n, n in [-126, 0]
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return p * scale;
}

// Per-surfel constants, loaded once per (surfel, tile) so that the lane loops see only registers
// (a conditional load of a loop-invariant address stops GCC vectorising the loop).
struct SurfConst {
  float a0, a1, a2, b0, b1, b2, c0, c1, c2;  // k A, k B, k C
  float tw0, tw1, tw2;                       // T_w
  float cx, cy, o, cut, inv_zc;
};

MR_INLINE SurfConst surf_const(const float* MR_RESTRICT ps) {
  SurfConst sc;
  sc.a0 = ps[P_A + 0];
  sc.a1 = ps[P_A + 1];
  sc.a2 = ps[P_A + 2];
  sc.b0 = ps[P_B + 0];
  sc.b1 = ps[P_B + 1];
  sc.b2 = ps[P_B + 2];
  sc.c0 = ps[P_C + 0];
  sc.c1 = ps[P_C + 1];
  sc.c2 = ps[P_C + 2];
  sc.tw0 = ps[P_TW + 0];
  sc.tw1 = ps[P_TW + 1];
  sc.tw2 = ps[P_TW + 2];
  sc.cx = ps[P_CX];
  sc.cy = ps[P_CY];
  sc.o = ps[P_O];
  sc.cut = ps[P_CUT];
  sc.inv_zc = ps[P_INVZC];
  return sc;
}

// Whether any of WIDTH pixels of one tile row, from x0 on, can reach rho <= cut, without a division
// or an exp: rho_2d <= cut or (not grazing and q_xy^2 <= cut q_z^2). Used to trim an entry's rows
// from both ends; a row where no pixel passes contributes nothing, and the cut is widened by 1e-3
// so that rounding never trims a hit.
template <int WIDTH>
MR_INLINE bool row_may_hit(const SurfConst& sc, float x0, float y) {
  const float cut = sc.cut * 1.001f;
  const float dy = y - sc.cy;
  const float r0 = dy * sc.b0 + sc.c0, r1 = dy * sc.b1 + sc.c1, r2 = dy * sc.b2 + sc.c2;
  const float dy2 = LOWPASS * dy * dy;
  int any = 0;
#pragma omp simd reduction(| : any)
  for (int l = 0; l < WIDTH; ++l) {
    const float dx = (x0 + (float)l) - sc.cx;
    const float qx = dx * sc.a0 + r0;
    const float qy = dx * sc.a1 + r1;
    const float qz = dx * sc.a2 + r2;
    const float qxy2 = qx * qx + qy * qy, qz2 = qz * qz;
    const bool in3 = (qxy2 < PARALLEL_RATIO * qz2) & (qxy2 <= cut * qz2);
    const bool in2 = LOWPASS * dx * dx + dy2 <= cut;
    any |= (in3 | in2) ? 1 : 0;
  }
  return any != 0;
}

// Everything the forward and backward passes need of one pixel-surfel pair, the pixel given by
// its offset (dx, dy) from the projected centre. Forward and backward call this same function in
// the same loop shape so that they agree bit for bit on which pairs contribute (the backward pass
// recovers transmittance by dividing through the same alphas).
struct Pair {
  float alpha;  // min(0.99, o G)
  float gauss;  // G = exp(-rho / 2)
  float z;      // intersection depth (centre depth where the low-pass filter wins)
  float inv_z;  // 1 / z
  float u, v;   // splat coordinates (valid where use3)
  float inv_qz; // 1 / q_z (valid where use3)
  bool use3;    // rho_3d <= rho_2d (and the ray is not grazing)
  bool hit;     // alpha >= 1/255 and z >= near
  bool open;    // o G < 0.99
};

MR_INLINE Pair eval_pair(const SurfConst& sc, float dx, float dy, float near_plane) {
  Pair p;
  const float qx = dx * sc.a0 + (dy * sc.b0 + sc.c0);
  const float qy = dx * sc.a1 + (dy * sc.b1 + sc.c1);
  const float qz = dx * sc.a2 + (dy * sc.b2 + sc.c2);
  const float qxy2 = qx * qx + qy * qy;
  const float qz2 = qz * qz;
  const float rho2 = LOWPASS * (dx * dx + dy * dy);
  // Grazing rays (q_xy^2 >= 1e4 q_z^2, which includes q = 0) have rho_3d = +inf: the low-pass
  // filter decides. Otherwise rho_3d <= rho_2d  <=>  q_xy^2 <= rho_2d q_z^2, without a division.
  const bool grazing = qxy2 >= PARALLEL_RATIO * qz2;
  // zq = q . T_w, so that the intersection depth is z = zq / q_z. One division yields both
  // 1 / q_z and 1 / z: r = 1 / (q_z zq), 1 / q_z = zq r, 1 / z = q_z^2 r. Where q_z zq <= 0 the
  // intersection lies behind the camera (z <= 0 < near), so such a pair can only count through
  // the low-pass branch.
  const float zq = qx * sc.tw0 + qy * sc.tw1 + qz * sc.tw2;
  const float den = qz * zq;
  const bool front = den > 1e-30f;
  p.use3 = !grazing & (qxy2 <= rho2 * qz2);
  const float r = 1.0f / (front ? den : 1.0f);
  p.inv_qz = zq * r;
  p.u = qx * p.inv_qz;
  p.v = qy * p.inv_qz;
  const float rho3 = p.u * p.u + p.v * p.v;
  const float rho = p.use3 ? rho3 : rho2;
  p.z = p.use3 ? zq * p.inv_qz : sc.tw2;
  p.inv_z = p.use3 ? qz2 * r : sc.inv_zc;
  p.gauss = exp_nonpositive(-0.5f * rho);
  const float a = sc.o * p.gauss;
  p.open = a < ALPHA_MAX;  // the clamp is not active: alpha has a gradient
  p.alpha = p.open ? a : ALPHA_MAX;
  const bool pre = rho <= sc.cut;
  // min(a, 0.99) >= 1/255 iff a >= 1/255. Bitwise, not short-circuit: selects between booleans
  // defeat GCC's vectoriser.
  p.hit = pre & (a >= ALPHA_MIN) & (!p.use3 | front) & (p.z >= near_plane);
  return p;
}

// An entry visits the lanes [w0, w0 + WIDTH) of its rows: the whole tile row (WIDTH = TILE), or
// NARROW lanes where the footprint box's columns in the tile fit in NARROW (most entries of small
// surfels: a box is ~7 px wide). Lanes outside the box never contribute, so which lanes an entry
// visits changes no result; forward and backward choose alike (entry_window).
constexpr int NARROW = 8;

struct Window {
  int w0;
  bool narrow;
};

MR_INLINE Window entry_window(const Box& box, int x0) {
  const int c_lo = std::max(box.x0 - x0, 0), c_hi = std::min(box.x1 - x0, TILE);
  if (c_hi - c_lo <= NARROW) return {std::min(c_lo, TILE - NARROW), true};
  return {0, false};
}

// The rows [r_lo, r_hi) of a tile (origin x0, y0) that surfel sc may reach in the lanes
// [x0 + w0, x0 + w0 + WIDTH): the box rows trimmed from both ends by row_may_hit. Empty when
// r_lo >= r_hi.
template <int WIDTH>
MR_INLINE void trim_rows(const SurfConst& sc, int x0, int y0, int& r_lo, int& r_hi) {
  while (r_lo < r_hi && !row_may_hit<WIDTH>(sc, (float)x0, (float)(y0 + r_lo))) ++r_lo;
  while (r_hi > r_lo && !row_may_hit<WIDTH>(sc, (float)x0, (float)(y0 + r_hi - 1))) --r_hi;
}

}  // namespace mr
