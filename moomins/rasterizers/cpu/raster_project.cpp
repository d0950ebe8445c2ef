// Projection of camera-frame surfels (forward and backward), footprint boxes and depth order.
//
// The same definitions as moomins/rasterizers/projection.py (the torch projection shared by the
// other backends), computed per surfel in double and stored in float32. In C++ because the torch
// version costs more than the whole compositing pass at 80k surfels (dozens of small tensor ops
// forward and backward); tests check the two agree.
#include "raster_plan.h"

#include <algorithm>

namespace mr {

namespace {

// ln(x) for x >= 1e-30, to ~1e-12 relative, in a form compilers vectorise (libm's log is a call
// that blocks vectorisation without fast-math): x = m 2^e, ln m = 2 atanh((m - 1) / (m + 1)).
MR_INLINE double log_positive(double x) {
  int64_t bits;
  std::memcpy(&bits, &x, sizeof(bits));
  const int64_t mbits = (bits & 0xfffffffffffffLL) | 0x3ff0000000000000LL;  // m in [1, 2)
  double m;
  std::memcpy(&m, &mbits, sizeof(m));
  // The exponent field as a double without an int64 -> double conversion (AVX2 has none, and
  // GCC then leaves the whole loop scalar): 2^52 + field, minus 2^52.
  const int64_t ebits = ((bits >> 52) & 0x7ff) | 0x4330000000000000LL;
  double e;
  std::memcpy(&e, &ebits, sizeof(e));
  e -= 4503599627370496.0 + 1023.0;
  const bool high = m > 1.4142135623730951;  // to [sqrt(1/2), sqrt(2)): |s| <= 0.172
  m = high ? 0.5 * m : m;
  e = high ? e + 1.0 : e;
  const double s = (m - 1.0) / (m + 1.0), s2 = s * s;
  const double p = s2 * (1.0 / 3 + s2 * (1.0 / 5 + s2 * (1.0 / 7 + s2 * (1.0 / 9 + s2 * (1.0 / 11 + s2 * (1.0 / 13))))));
  return e * 0.69314718055994530942 + 2.0 * s * (1.0 + p);
}

MR_INLINE double max3(double a, double b, double c) { return std::max(a, std::max(b, c)); }

// The per-surfel values project_all computes, structure of arrays over a chunk of surfels.
constexpr int kChunk = 64;
struct ProjChunk {
  double in[10][kChunk];  // quats (4), means (3), scales (2), opacity, gathered from the AoS inputs
  float rt[9][kChunk], planes[9][kChunk], huv[6][kChunk], normals[3][kChunk];
  float center[2][kChunk], ndc[2][kChunk], facing[kChunk], rho[kChunk], k[kChunk];
  double box[4][kChunk], visible[kChunk];  // doubles: a double-mask select into int32 does not vectorise
};

// One chunk, branch-free and with scalar locals only, so that the loop vectorises across surfels.
void project_chunk(const Plan& plan, const float* MR_RESTRICT opacities, int64_t i0, int n, ProjChunk& out) {
  for (int t = 0; t < n; ++t) {
    const int64_t i = i0 + t;
    for (int c = 0; c < 4; ++c) out.in[c][t] = plan.quats[4 * i + c];
    for (int c = 0; c < 3; ++c) out.in[4 + c][t] = plan.means[3 * i + c];
    for (int c = 0; c < 2; ++c) out.in[7 + c][t] = plan.scales[2 * i + c];
    out.in[9][t] = opacities[i];
  }
  const double k00 = plan.K[0], k01 = plan.K[1], k02 = plan.K[2], k10 = plan.K[3], k11 = plan.K[4];
  const double k12 = plan.K[5], k20 = plan.K[6], k21 = plan.K[7], k22 = plan.K[8];
  const double W = plan.f.width, H = plan.f.height;
  const double near_plane = plan.f.near_plane_d, far_plane = plan.f.far_plane_d;
  const double big = std::max(W, H) * 4.0 + 16.0;
#pragma omp simd
  for (int t = 0; t < n; ++t) {
    // Unit quaternion (clamped norm, as the torch code) and the rotation's columns t_u, t_v, n.
    double qw = out.in[0][t], qx = out.in[1][t], qy = out.in[2][t], qz = out.in[3][t];
    const double inv_norm = 1.0 / std::max(std::sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12);
    qw *= inv_norm, qx *= inv_norm, qy *= inv_norm, qz *= inv_norm;
    const double r00 = 1 - 2 * (qy * qy + qz * qz), r01 = 2 * (qx * qy - qw * qz), r02 = 2 * (qx * qz + qw * qy);
    const double r10 = 2 * (qx * qy + qw * qz), r11 = 1 - 2 * (qx * qx + qz * qz), r12 = 2 * (qy * qz - qw * qx);
    const double r20 = 2 * (qx * qz - qw * qy), r21 = 2 * (qy * qz + qw * qx), r22 = 1 - 2 * (qx * qx + qy * qy);
    const double px = out.in[4][t], py = out.in[5][t], pz = out.in[6][t];
    const double su = out.in[7][t], sv = out.in[8][t];
    // Columns of K [s_u t_u, s_v t_v, p]; rows T_u = (u0, v0, p0), T_v = (u1, v1, p1), T_w = (u2, v2, p2).
    const double u0 = su * (k00 * r00 + k01 * r10 + k02 * r20), u1 = su * (k10 * r00 + k11 * r10 + k12 * r20);
    const double u2 = su * (k20 * r00 + k21 * r10 + k22 * r20);
    const double v0 = sv * (k00 * r01 + k01 * r11 + k02 * r21), v1 = sv * (k10 * r01 + k11 * r11 + k12 * r21);
    const double v2 = sv * (k20 * r01 + k21 * r11 + k22 * r21);
    const double p0 = k00 * px + k01 * py + k02 * pz, p1 = k10 * px + k11 * py + k12 * pz;
    const double p2 = k20 * px + k21 * py + k22 * pz;
    const double inv_z = 1.0 / std::max(pz, 1e-12);
    const double cx = p0 * inv_z, cy = p1 * inv_z;
    // means2d: the centre in NDC, from K p / (K p)_z like projection._project_points.
    const double inv_hz = 1.0 / std::max(p2, 1e-12);
    out.ndc[0][t] = (float)((2.0 * (p0 * inv_hz) + 1.0) / W - 1.0);
    out.ndc[1][t] = (float)((2.0 * (p1 * inv_hz) + 1.0) / H - 1.0);
    const double flip = (r02 * px + r12 * py + r22 * pz) > 0 ? -1.0 : 1.0;
    const double o = out.in[9][t];
    const double rho_cut = 2.0 * log_positive(std::max(255.0 * o, 1e-30));
    // projection.footprint_boxes: the box of the image of u^2 + v^2 <= rho_cut under the
    // homography (dual conic Q = M diag(r^2, r^2, -1) M^T) joined with the low-pass disc, one
    // pixel of margin, the whole image when the ellipse reaches behind the camera, clipped.
    const double r2 = std::max(rho_cut, 0.0);
    const double q00 = r2 * (u0 * u0 + v0 * v0) - p0 * p0, q11 = r2 * (u1 * u1 + v1 * v1) - p1 * p1;
    const double q02 = r2 * (u0 * u2 + v0 * v2) - p0 * p2, q12 = r2 * (u1 * u2 + v1 * v2) - p1 * p2;
    const double q22 = r2 * (u2 * u2 + v2 * v2) - p2 * p2;
    const bool bounded = q22 < -1e-12 * (std::fabs(q00) + std::fabs(q11) + 1.0);
    const double q22s = bounded ? q22 : -1.0;
    const double iq = 1.0 / q22s;
    const double hx = std::sqrt(std::max(q02 * q02 - q00 * q22s, 0.0)) * -iq;
    const double hy = std::sqrt(std::max(q12 * q12 - q11 * q22s, 0.0)) * -iq;
    const double disc = std::sqrt(0.5 * r2);
    const double ex = q02 * iq, ey = q12 * iq;
    const double lo_x = bounded ? std::min(ex - hx, cx - disc) : -big;
    const double lo_y = bounded ? std::min(ey - hy, cy - disc) : -big;
    const double hi_x = bounded ? std::max(ex + hx, cx + disc) : big;
    const double hi_y = bounded ? std::max(ey + hy, cy + disc) : big;
    // floor(clamp) + margin, NaN (degenerate transforms) -> 0 as torch.nan_to_num, clip to image.
    double x0 = std::floor(std::min(std::max(lo_x, -big), big)) - 1.0;
    double y0 = std::floor(std::min(std::max(lo_y, -big), big)) - 1.0;
    double x1 = std::floor(std::min(std::max(hi_x, -big), big)) + 2.0;
    double y1 = std::floor(std::min(std::max(hi_y, -big), big)) + 2.0;
    x0 = std::min(std::max(x0 == x0 ? x0 : 0.0, 0.0), W);
    y0 = std::min(std::max(y0 == y0 ? y0 : 0.0, 0.0), H);
    x1 = std::min(std::max(x1 == x1 ? x1 : 0.0, 0.0), W);
    y1 = std::min(std::max(y1 == y1 ? y1 : 0.0, 0.0), H);
    // A product of 0/1 doubles, not a chain of bools (GCC's vectoriser fails on bool selects).
    const double visible = (pz > near_plane ? 1.0 : 0.0) * (pz < far_plane ? 1.0 : 0.0) *
                           (o > (double)ALPHA_MIN ? 1.0 : 0.0) * (r2 > 0.0 ? 1.0 : 0.0) * (x0 < x1 ? 1.0 : 0.0) *
                           (y0 < y1 ? 1.0 : 0.0);
    out.box[0][t] = visible * x0;
    out.box[1][t] = visible * y0;
    out.box[2][t] = visible * x1;
    out.box[3][t] = visible * y1;
    out.visible[t] = visible;
    // The centre-relative planes of raster_common.h, in double: the kernels then evaluate
    // q = dx A + dy B + C in float32 without the cancellation of the image-coordinate form. The
    // reference point is the float32 centre, the value the kernels subtract from x and y.
    const float fcx = (float)cx, fcy = (float)cy;
    const double hu0 = (double)fcx * u2 - u0, hu1 = (double)fcx * v2 - v0, hu2 = (double)fcx * p2 - p0;
    const double hv0 = (double)fcy * u2 - u1, hv1 = (double)fcy * v2 - v1, hv2 = (double)fcy * p2 - p1;
    // A = T_w x H_v, B = H_u x T_w, C = H_u x H_v (T_w = (u2, v2, p2)).
    const double A0 = v2 * hv2 - p2 * hv1, A1 = p2 * hv0 - u2 * hv2, A2 = u2 * hv1 - v2 * hv0;
    const double B0 = hu1 * p2 - hu2 * v2, B1 = hu2 * u2 - hu0 * p2, B2 = hu0 * v2 - hu1 * u2;
    const double C0 = hu1 * hv2 - hu2 * hv1, C1 = hu2 * hv0 - hu0 * hv2, C2 = hu0 * hv1 - hu1 * hv0;
    const double size = max3(std::fabs(A0), std::fabs(A1), std::fabs(A2)) * W +
                        max3(std::fabs(B0), std::fabs(B1), std::fabs(B2)) * H +
                        max3(std::fabs(C0), std::fabs(C1), std::fabs(C2));
    const double k = (size > 0.0) & (size < 1e300) ? 1.0 / size : 1.0;
    out.planes[0][t] = (float)(k * A0), out.planes[1][t] = (float)(k * A1), out.planes[2][t] = (float)(k * A2);
    out.planes[3][t] = (float)(k * B0), out.planes[4][t] = (float)(k * B1), out.planes[5][t] = (float)(k * B2);
    out.planes[6][t] = (float)(k * C0), out.planes[7][t] = (float)(k * C1), out.planes[8][t] = (float)(k * C2);
    out.k[t] = (float)k;
    out.huv[0][t] = (float)hu0, out.huv[1][t] = (float)hu1, out.huv[2][t] = (float)hu2;
    out.huv[3][t] = (float)hv0, out.huv[4][t] = (float)hv1, out.huv[5][t] = (float)hv2;
    out.rt[0][t] = (float)u0, out.rt[1][t] = (float)v0, out.rt[2][t] = (float)p0;
    out.rt[3][t] = (float)u1, out.rt[4][t] = (float)v1, out.rt[5][t] = (float)p1;
    out.rt[6][t] = (float)u2, out.rt[7][t] = (float)v2, out.rt[8][t] = (float)p2;
    out.center[0][t] = fcx, out.center[1][t] = fcy;
    out.normals[0][t] = (float)(flip * r02), out.normals[1][t] = (float)(flip * r12);
    out.normals[2][t] = (float)(flip * r22);
    out.facing[t] = (float)flip;
    out.rho[t] = (float)rho_cut;
  }
}

}  // namespace

void project_all(Plan& plan, const float* opacities) {
  const int64_t M = plan.M;
  plan.rt.resize(9 * M);
  plan.centers.resize(2 * M);
  plan.ndc.resize(2 * M);
  plan.normals.resize(3 * M);
  plan.facing.resize(M);
  plan.rho_cut.resize(M);
  plan.planes.resize(9 * M);
  plan.kscale.resize(M);
  plan.huv.resize(6 * M);
  plan.bboxes.resize(4 * M);
  plan.visible.resize(M);
  const int64_t chunks = (M + kChunk - 1) / kChunk;
#pragma omp parallel num_threads(plan.nthreads)
  {
    ProjChunk out;
#pragma omp for schedule(dynamic, 16)
    for (int64_t c = 0; c < chunks; ++c) {
      const int64_t i0 = c * kChunk;
      const int n = (int)std::min<int64_t>(kChunk, M - i0);
      project_chunk(plan, opacities, i0, n, out);
      // Scatter the structure of arrays into the per-surfel (AoS) layout the other stages use.
      for (int t = 0; t < n; ++t) {
        const int64_t i = i0 + t;
        for (int c9 = 0; c9 < 9; ++c9) {
          plan.rt[9 * i + c9] = out.rt[c9][t];
          plan.planes[9 * i + c9] = out.planes[c9][t];
        }
        for (int c6 = 0; c6 < 6; ++c6) plan.huv[6 * i + c6] = out.huv[c6][t];
        for (int c3 = 0; c3 < 3; ++c3) plan.normals[3 * i + c3] = out.normals[c3][t];
        for (int c4 = 0; c4 < 4; ++c4) plan.bboxes[4 * i + c4] = (int32_t)out.box[c4][t];
        plan.centers[2 * i] = out.center[0][t];
        plan.centers[2 * i + 1] = out.center[1][t];
        plan.ndc[2 * i] = out.ndc[0][t];
        plan.ndc[2 * i + 1] = out.ndc[1][t];
        plan.facing[i] = out.facing[t];
        plan.rho_cut[i] = out.rho[t];
        plan.kscale[i] = out.k[t];
        plan.visible[i] = out.visible[t] != 0.0 ? 1 : 0;
      }
    }
  }
}

// Visible surfels in ascending centre depth, ties by index: a stable LSD radix sort of the float
// bits (visible depths are > near > 0, so their bit patterns order like the values). The items
// carry their key (key << 32 | i), so no pass reads a key at random (15 -> 8 ms for 400k).
void sort_visible(Plan& plan) {
  std::vector<uint64_t> a, b;
  a.reserve(plan.M);
  for (int64_t i = 0; i < plan.M; ++i) {
    if (!plan.visible[i]) continue;
    uint32_t key;
    std::memcpy(&key, &plan.means[3 * i + 2], sizeof(key));
    a.push_back((uint64_t)key << 32 | (uint64_t)i);  // i < 2^31 (mr_plan_create checks M)
  }
  b.resize(a.size());
  for (int shift = 32; shift < 64; shift += 11) {
    int64_t count[2049] = {0};
    for (uint64_t item : a) count[((item >> shift) & 2047) + 1] += 1;
    for (int d = 0; d < 2048; ++d) count[d + 1] += count[d];
    for (uint64_t item : a) b[count[(item >> shift) & 2047]++] = item;
    a.swap(b);
  }
  plan.n = (int64_t)a.size();
  plan.sel.resize(plan.n);
  for (int64_t s = 0; s < plan.n; ++s) plan.sel[s] = (int64_t)(a[s] & 0xffffffffu);
}

void project_backward_chunk(const Plan& plan, int64_t i0, int n, SurfelGradChunk& c) {
  // Gather the chunk's per-surfel inputs into structure-of-arrays doubles (strided loads in the
  // vector loop below would stop it vectorising).
  double in[26][kGradChunk];
  for (int t = 0; t < n; ++t) {
    const int64_t i = i0 + t;
    for (int k = 0; k < 4; ++k) in[k][t] = plan.quats[4 * i + k];
    for (int k = 0; k < 3; ++k) in[4 + k][t] = plan.means[3 * i + k];
    for (int k = 0; k < 2; ++k) in[7 + k][t] = plan.scales[2 * i + k];
    for (int k = 0; k < 3; ++k) in[9 + k][t] = plan.rt[9 * i + 6 + k];
    for (int k = 0; k < 6; ++k) in[12 + k][t] = plan.huv[6 * i + k];
    in[18][t] = plan.centers[2 * i];
    in[19][t] = plan.centers[2 * i + 1];
    in[20][t] = plan.kscale[i];
    in[21][t] = plan.facing[i];
  }
  const double k00 = plan.K[0], k01 = plan.K[1], k02 = plan.K[2], k10 = plan.K[3], k11 = plan.K[4];
  const double k12 = plan.K[5], k20 = plan.K[6], k21 = plan.K[7], k22 = plan.K[8];
  const double half_w = 0.5 * plan.f.width, half_h = 0.5 * plan.f.height;
#pragma omp simd
  for (int t = 0; t < n; ++t) {
    const double ks = in[20][t];
    // dL/d(A, B, C) of q = dx A + dy B + C with A = T_w x H_v, B = H_u x T_w, C = H_u x H_v,
    // H_u = c_x T_w - T_u, H_v = c_y T_w - T_v (c a constant reference point); for
    // L = g . (a x b), dL/da = b x g and dL/db = g x a. In double: the terms cancel.
    const double ga0 = ks * c.sums[G_A][t], ga1 = ks * c.sums[G_A + 1][t], ga2 = ks * c.sums[G_A + 2][t];
    const double gb0 = ks * c.sums[G_B][t], gb1 = ks * c.sums[G_B + 1][t], gb2 = ks * c.sums[G_B + 2][t];
    const double gc0 = ks * c.sums[G_C][t], gc1 = ks * c.sums[G_C + 1][t], gc2 = ks * c.sums[G_C + 2][t];
    const double w0 = in[9][t], w1 = in[10][t], w2 = in[11][t];
    const double u0 = in[12][t], u1 = in[13][t], u2 = in[14][t];  // H_u
    const double v0 = in[15][t], v1 = in[16][t], v2 = in[17][t];  // H_v
    // d_hu = T_w x GB + H_v x GC; d_hv = GA x T_w + GC x H_u; d_tw = H_v x GA + GB x H_u.
    const double dhu0 = (w1 * gb2 - w2 * gb1) + (v1 * gc2 - v2 * gc1);
    const double dhu1 = (w2 * gb0 - w0 * gb2) + (v2 * gc0 - v0 * gc2);
    const double dhu2 = (w0 * gb1 - w1 * gb0) + (v0 * gc1 - v1 * gc0);
    const double dhv0 = (ga1 * w2 - ga2 * w1) + (gc1 * u2 - gc2 * u1);
    const double dhv1 = (ga2 * w0 - ga0 * w2) + (gc2 * u0 - gc0 * u2);
    const double dhv2 = (ga0 * w1 - ga1 * w0) + (gc0 * u1 - gc1 * u0);
    const double dtw0 = (v1 * ga2 - v2 * ga1) + (gb1 * u2 - gb2 * u1);
    const double dtw1 = (v2 * ga0 - v0 * ga2) + (gb2 * u0 - gb0 * u2);
    const double dtw2 = (v0 * ga1 - v1 * ga0) + (gb0 * u1 - gb1 * u0);
    const double cx = in[18][t], cy = in[19][t];
    // dL/d(ray transform): rows T_u, T_v, T_w (columns: K s_u t_u, K s_v t_v, K p).
    const double gtu0 = -dhu0, gtu1 = -dhu1, gtu2 = -dhu2;
    const double gtv0 = -dhv0, gtv1 = -dhv1, gtv2 = -dhv2;
    const double gtw0 = dtw0 + cx * dhu0 + cy * dhv0 + c.sums[G_TW][t];
    const double gtw1 = dtw1 + cx * dhu1 + cy * dhv1 + c.sums[G_TW + 1][t];
    const double gtw2 = dtw2 + cx * dhu2 + cy * dhv2 + c.sums[G_TW + 2][t];
    const double gcx = c.sums[G_CX][t], gcy = c.sums[G_CY][t];

    // The projection: centre = (K p)_xy / z, z = p_z.
    double qw = in[0][t], qx = in[1][t], qy = in[2][t], qz = in[3][t];
    const double norm = std::max(std::sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12);
    const double inv_norm = 1.0 / norm;
    qw *= inv_norm, qx *= inv_norm, qy *= inv_norm, qz *= inv_norm;
    const double r00 = 1 - 2 * (qy * qy + qz * qz), r01 = 2 * (qx * qy - qw * qz);
    const double r10 = 2 * (qx * qy + qw * qz), r11 = 1 - 2 * (qx * qx + qz * qz);
    const double r20 = 2 * (qx * qz - qw * qy), r21 = 2 * (qy * qz + qw * qx);
    const double px = in[4][t], py = in[5][t], pz = in[6][t];
    const double su = in[7][t], sv = in[8][t];
    const double z = std::max(pz, 1e-12), inv_z = 1.0 / z;
    const double cp0 = k00 * px + k01 * py + k02 * pz, cp1 = k10 * px + k11 * py + k12 * pz;
    // dL/d(K p), the centre's share included; then through K: dL/dp = K^T dL/d(K p).
    const double gp0 = gtu2 + gcx * inv_z, gp1 = gtv2 + gcy * inv_z, gp2 = gtw2;
    c.out[0][t] = (float)(k00 * gp0 + k10 * gp1 + k20 * gp2);
    c.out[1][t] = (float)(k01 * gp0 + k11 * gp1 + k21 * gp2);
    c.out[2][t] = (float)(k02 * gp0 + k12 * gp1 + k22 * gp2 - (gcx * cp0 + gcy * cp1) * inv_z * inv_z);
    // means2d shifts (K p)_x by (W/2) z per NDC unit (and y by H/2): the densification signal.
    c.out[9][t] = (float)(half_w * z * gp0);
    c.out[10][t] = (float)(half_h * z * gp1);
    // Columns K s_u t_u and K s_v t_v: dL/dt_u = s_u K^T g_u, dL/ds_u = t_u . K^T g_u.
    // (Column u of the ray transform is (T_u.x, T_v.x, T_w.x), column v the .y entries.)
    const double ku0 = k00 * gtu0 + k10 * gtv0 + k20 * gtw0, ku1 = k01 * gtu0 + k11 * gtv0 + k21 * gtw0;
    const double ku2 = k02 * gtu0 + k12 * gtv0 + k22 * gtw0;
    const double kv0 = k00 * gtu1 + k10 * gtv1 + k20 * gtw1, kv1 = k01 * gtu1 + k11 * gtv1 + k21 * gtw1;
    const double kv2 = k02 * gtu1 + k12 * gtv1 + k22 * gtw1;
    c.out[7][t] = (float)(ku0 * r00 + ku1 * r10 + ku2 * r20);
    c.out[8][t] = (float)(kv0 * r01 + kv1 * r11 + kv2 * r21);
    // G = dL/dR: columns dL/dt_u, dL/dt_v, dL/dn (the normal flipped to face the camera).
    const double flip = in[21][t];
    const double G00 = su * ku0, G10 = su * ku1, G20 = su * ku2;
    const double G01 = sv * kv0, G11 = sv * kv1, G21 = sv * kv2;
    const double G02 = flip * c.sums[G_N][t], G12 = flip * c.sums[G_N + 1][t], G22 = flip * c.sums[G_N + 2][t];
    const double gqw = 2 * (-qz * G01 + qy * G02 + qz * G10 - qx * G12 - qy * G20 + qx * G21);
    const double gqx = 2 * (qy * G01 + qz * G02 + qy * G10 - 2 * qx * G11 - qw * G12 + qz * G20 + qw * G21 - 2 * qx * G22);
    const double gqy = 2 * (-2 * qy * G00 + qx * G01 + qw * G02 + qx * G10 + qz * G12 - qw * G20 + qz * G21 - 2 * qy * G22);
    const double gqz = 2 * (-2 * qz * G00 - qw * G01 + qx * G02 + qw * G10 - 2 * qz * G11 + qy * G12 + qx * G20 + qy * G21);
    // Through q / |q|: (g - q (q . g)) / |q| (where the clamp holds it has no gradient).
    const double dot = norm > 1e-12 ? gqw * qw + gqx * qx + gqy * qy + gqz * qz : 0.0;
    c.out[3][t] = (float)((gqw - qw * dot) * inv_norm);
    c.out[4][t] = (float)((gqx - qx * dot) * inv_norm);
    c.out[5][t] = (float)((gqy - qy * dot) * inv_norm);
    c.out[6][t] = (float)((gqz - qz * dot) * inv_norm);
  }
}

}  // namespace mr
