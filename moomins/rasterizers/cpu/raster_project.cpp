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

struct Rot {
  double m[3][3];  // m[row][col]; columns t_u, t_v, n
};

MR_INLINE Rot rotation(const double q[4]) {
  const double w = q[0], x = q[1], y = q[2], z = q[3];
  Rot r;
  r.m[0][0] = 1 - 2 * (y * y + z * z);
  r.m[0][1] = 2 * (x * y - w * z);
  r.m[0][2] = 2 * (x * z + w * y);
  r.m[1][0] = 2 * (x * y + w * z);
  r.m[1][1] = 1 - 2 * (x * x + z * z);
  r.m[1][2] = 2 * (y * z - w * x);
  r.m[2][0] = 2 * (x * z - w * y);
  r.m[2][1] = 2 * (y * z + w * x);
  r.m[2][2] = 1 - 2 * (x * x + y * y);
  return r;
}

// Unit quaternion and the norm it was divided by (clamped like the torch code).
MR_INLINE double unit_quat(const float* qi, double q[4]) {
  double norm = 0.0;
  for (int c = 0; c < 4; ++c) norm += (double)qi[c] * qi[c];
  norm = std::max(std::sqrt(norm), 1e-12);
  for (int c = 0; c < 4; ++c) q[c] = qi[c] / norm;
  return norm;
}

MR_INLINE void mat_vec(const double* K, const double v[3], double out[3]) {
  for (int r = 0; r < 3; ++r) out[r] = K[3 * r] * v[0] + K[3 * r + 1] * v[1] + K[3 * r + 2] * v[2];
}

MR_INLINE void mat_t_vec(const double* K, const double v[3], double out[3]) {
  for (int c = 0; c < 3; ++c) out[c] = K[c] * v[0] + K[3 + c] * v[1] + K[6 + c] * v[2];
}

}  // namespace

// ln(x) for x >= 1e-30, to ~1e-12 relative, in a form compilers vectorise (libm's log is a call
// that blocks vectorisation without fast-math): x = m 2^e, ln m = 2 atanh((m - 1) / (m + 1)).
static MR_INLINE double log_positive(double x) {
  int64_t bits;
  std::memcpy(&bits, &x, sizeof(bits));
  const int64_t mbits = (bits & 0xfffffffffffffLL) | 0x3ff0000000000000LL;  // m in [1, 2)
  double m;
  std::memcpy(&m, &mbits, sizeof(m));
  double e = (double)(((bits >> 52) & 0x7ff) - 1023);
  const bool high = m > 1.4142135623730951;  // to [sqrt(1/2), sqrt(2)): |s| <= 0.172
  m = high ? 0.5 * m : m;
  e = high ? e + 1.0 : e;
  const double s = (m - 1.0) / (m + 1.0), s2 = s * s;
  const double p = s2 * (1.0 / 3 + s2 * (1.0 / 5 + s2 * (1.0 / 7 + s2 * (1.0 / 9 + s2 * (1.0 / 11 + s2 * (1.0 / 13))))));
  return e * 0.69314718055994530942 + 2.0 * s * (1.0 + p);
}

static MR_INLINE double max3(double a, double b, double c) { return std::max(a, std::max(b, c)); }

// The per-surfel values project_all computes, structure of arrays over a chunk of surfels.
constexpr int kChunk = 64;
struct ProjChunk {
  double in[10][kChunk];  // quats (4), means (3), scales (2), opacity, gathered from the AoS inputs
  float rt[9][kChunk], planes[9][kChunk], huv[6][kChunk], normals[3][kChunk];
  float center[2][kChunk], ndc[2][kChunk], facing[kChunk], rho[kChunk], k[kChunk];
  double box[4][kChunk], visible[kChunk];  // doubles: a double-mask select into int32 does not vectorise
};

// One chunk, branch-free and with scalar locals only, so that the loop vectorises across surfels.
static void project_chunk(const Plan& plan, const float* MR_RESTRICT opacities, int64_t i0, int n, ProjChunk& out) {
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
// bits (visible depths are > near > 0, so their bit patterns order like the values).
void sort_visible(Plan& plan) {
  std::vector<int64_t> a, b;
  a.reserve(plan.M);
  for (int64_t i = 0; i < plan.M; ++i)
    if (plan.visible[i]) a.push_back(i);
  b.resize(a.size());
  std::vector<uint32_t> key(plan.M);
  for (int64_t i : a) std::memcpy(&key[i], &plan.means[3 * i + 2], sizeof(uint32_t));
  for (int shift = 0; shift < 32; shift += 11) {
    int64_t count[2049] = {0};
    for (int64_t i : a) count[((key[i] >> shift) & 2047) + 1] += 1;
    for (int d = 0; d < 2048; ++d) count[d + 1] += count[d];
    for (int64_t i : a) b[count[(key[i] >> shift) & 2047]++] = i;
    a.swap(b);
  }
  plan.sel.swap(a);
  plan.n = (int64_t)plan.sel.size();
}

void project_backward_one(const Plan& plan, int64_t i, const double* g_rt, const double* g_center,
                          const float* g_normal, float* g_means, float* g_quats, float* g_scales,
                          float* g_means2d) {
  const double* K = plan.K;
  double q[4];
  const double norm = unit_quat(&plan.quats[4 * i], q);
  const Rot R = rotation(q);
  const double p[3] = {plan.means[3 * i], plan.means[3 * i + 1], plan.means[3 * i + 2]};
  const double su = plan.scales[2 * i], sv = plan.scales[2 * i + 1];
  const double z = std::max(p[2], 1e-12);
  double cp[3];
  mat_vec(K, p, cp);
  // rt[r][0] = (K s_u t_u)_r, rt[r][1] = (K s_v t_v)_r, rt[r][2] = (K p)_r; centre = (K p)_xy / z.
  const double g_cu[3] = {g_rt[0], g_rt[3], g_rt[6]};
  const double g_cv[3] = {g_rt[1], g_rt[4], g_rt[7]};
  const double g_cp[3] = {g_rt[2] + g_center[0] / z, g_rt[5] + g_center[1] / z, g_rt[8]};
  double gp[3];
  mat_t_vec(K, g_cp, gp);
  gp[2] -= (g_center[0] * cp[0] + g_center[1] * cp[1]) / (z * z);
  for (int c = 0; c < 3; ++c) g_means[c] = (float)gp[c];
  // means2d shifts (K p)_x by (W/2) z per NDC unit (and y by H/2): the densification signal.
  g_means2d[0] = (float)(0.5 * plan.f.width * z * g_cp[0]);
  g_means2d[1] = (float)(0.5 * plan.f.height * z * g_cp[1]);

  double kt_gu[3], kt_gv[3];
  mat_t_vec(K, g_cu, kt_gu);
  mat_t_vec(K, g_cv, kt_gv);
  const double tu[3] = {R.m[0][0], R.m[1][0], R.m[2][0]};
  const double tv[3] = {R.m[0][1], R.m[1][1], R.m[2][1]};
  g_scales[0] = (float)(kt_gu[0] * tu[0] + kt_gu[1] * tu[1] + kt_gu[2] * tu[2]);
  g_scales[1] = (float)(kt_gv[0] * tv[0] + kt_gv[1] * tv[1] + kt_gv[2] * tv[2]);
  // G = dL/dR, columns dL/dt_u, dL/dt_v, dL/dn.
  double G[3][3];
  const double flip = plan.facing[i];
  for (int r = 0; r < 3; ++r) {
    G[r][0] = su * kt_gu[r];
    G[r][1] = sv * kt_gv[r];
    G[r][2] = flip * g_normal[r];
  }
  const double w = q[0], x = q[1], y = q[2], zq = q[3];
  double gq[4];
  gq[0] = 2 * (-zq * G[0][1] + y * G[0][2] + zq * G[1][0] - x * G[1][2] - y * G[2][0] + x * G[2][1]);
  gq[1] = 2 * (y * G[0][1] + zq * G[0][2] + y * G[1][0] - 2 * x * G[1][1] - w * G[1][2] + zq * G[2][0] +
               w * G[2][1] - 2 * x * G[2][2]);
  gq[2] = 2 * (-2 * y * G[0][0] + x * G[0][1] + w * G[0][2] + x * G[1][0] + zq * G[1][2] - w * G[2][0] +
               zq * G[2][1] - 2 * y * G[2][2]);
  gq[3] = 2 * (-2 * zq * G[0][0] - w * G[0][1] + x * G[0][2] + w * G[1][0] - 2 * zq * G[1][1] + y * G[1][2] +
               x * G[2][0] + y * G[2][1]);
  // Through q / |q|: (g - q (q . g)) / |q| (the clamp, where active, has no gradient).
  const double dot = (norm > 1e-12) ? gq[0] * q[0] + gq[1] * q[1] + gq[2] * q[2] + gq[3] * q[3] : 0.0;
  for (int c = 0; c < 4; ++c) g_quats[c] = (float)((gq[c] - q[c] * dot) / norm);
}

}  // namespace mr
