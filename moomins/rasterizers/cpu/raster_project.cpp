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

// projection.footprint_boxes: the box of the image of u^2 + v^2 <= rho_cut under the homography
// (via its dual conic Q = M diag(r^2, r^2, -1) M^T) joined with the low-pass disc, one pixel of
// margin, the whole image when the ellipse reaches behind the camera, clipped to the image.
void footprint_box(const double rt[9], const double center[2], double rho_cut, int W, int H, int32_t box[4]) {
  const double r2 = std::max(rho_cut, 0.0);
  if (!(r2 > 0.0)) {
    box[0] = box[1] = box[2] = box[3] = 0;
    return;
  }
  auto Q = [&](int a, int b) { return r2 * (rt[3 * a] * rt[3 * b] + rt[3 * a + 1] * rt[3 * b + 1]) - rt[3 * a + 2] * rt[3 * b + 2]; };
  const double q00 = Q(0, 0), q11 = Q(1, 1), q02 = Q(0, 2), q12 = Q(1, 2), q22 = Q(2, 2);
  const bool bounded = q22 < -1e-12 * (std::fabs(q00) + std::fabs(q11) + 1.0);
  const double big = (double)std::max(W, H) * 4.0 + 16.0;
  double lo[2], hi[2];
  if (bounded) {
    const double c[2] = {q02 / q22, q12 / q22};
    const double h[2] = {std::sqrt(std::max(q02 * q02 - q00 * q22, 0.0)) / std::fabs(q22),
                         std::sqrt(std::max(q12 * q12 - q11 * q22, 0.0)) / std::fabs(q22)};
    const double disc = std::sqrt(r2 / 2.0);
    for (int k = 0; k < 2; ++k) {
      lo[k] = std::min(c[k] - h[k], center[k] - disc);
      hi[k] = std::max(c[k] + h[k], center[k] + disc);
    }
  } else {
    lo[0] = lo[1] = -big;
    hi[0] = hi[1] = big;
  }
  const int limit[2] = {W, H};
  for (int k = 0; k < 2; ++k) {
    double a = std::floor(std::min(std::max(lo[k], -big), big)) - 1.0;
    double b = std::floor(std::min(std::max(hi[k], -big), big)) + 2.0;
    if (std::isnan(a)) a = 0.0;
    if (std::isnan(b)) b = 0.0;
    box[k] = (int32_t)std::min(std::max(a, 0.0), (double)limit[k]);
    box[k + 2] = (int32_t)std::min(std::max(b, 0.0), (double)limit[k]);
  }
}

MR_INLINE void cross_d(const double* a, const double* b, double* out) {
  out[0] = a[1] * b[2] - a[2] * b[1];
  out[1] = a[2] * b[0] - a[0] * b[2];
  out[2] = a[0] * b[1] - a[1] * b[0];
}

// The centre-relative planes of raster_common.h, in double: the rasterizer then evaluates
// q = dx A + dy B + C in float32 without the cancellation of the image-coordinate form.
void centre_planes(Plan& plan, int64_t i, const double rt[9], const double center[2]) {
  // The reference point is the float32 centre, the value the kernels subtract from x and y.
  const double cx = (double)(float)center[0], cy = (double)(float)center[1];
  const double* tu = rt;
  const double* tv = rt + 3;
  const double* tw = rt + 6;
  double hu[3], hv[3], abc[9];
  for (int c = 0; c < 3; ++c) {
    hu[c] = cx * tw[c] - tu[c];
    hv[c] = cy * tw[c] - tv[c];
  }
  cross_d(tw, hv, abc);
  cross_d(hu, tw, abc + 3);
  cross_d(hu, hv, abc + 6);
  auto max_abs3 = [](const double* v) { return std::max(std::fabs(v[0]), std::max(std::fabs(v[1]), std::fabs(v[2]))); };
  const double size = max_abs3(abc) * plan.f.width + max_abs3(abc + 3) * plan.f.height + max_abs3(abc + 6);
  const double k = (size > 0.0 && std::isfinite(size)) ? 1.0 / size : 1.0;
  for (int c = 0; c < 9; ++c) plan.planes[9 * i + c] = (float)(k * abc[c]);
  plan.kscale[i] = (float)k;
  for (int c = 0; c < 3; ++c) {
    plan.huv[6 * i + c] = (float)hu[c];
    plan.huv[6 * i + 3 + c] = (float)hv[c];
  }
}

}  // namespace

void project_all(Plan& plan, const float* opacities) {
  const int64_t M = plan.M;
  const int W = plan.f.width, H = plan.f.height;
  const double near_plane = plan.f.near_plane_d, far_plane = plan.f.far_plane_d;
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
  const double* K = plan.K;
// Dynamic chunks: on a shared machine a descheduled thread must not hold half the work.
#pragma omp parallel for schedule(dynamic, 1024) num_threads(plan.nthreads)
  for (int64_t i = 0; i < M; ++i) {
    double q[4];
    unit_quat(&plan.quats[4 * i], q);
    const Rot R = rotation(q);
    const double p[3] = {plan.means[3 * i], plan.means[3 * i + 1], plan.means[3 * i + 2]};
    const double su = plan.scales[2 * i], sv = plan.scales[2 * i + 1];
    const double tu[3] = {su * R.m[0][0], su * R.m[1][0], su * R.m[2][0]};
    const double tv[3] = {sv * R.m[0][1], sv * R.m[1][1], sv * R.m[2][1]};
    double cu[3], cv[3], cp[3];
    mat_vec(K, tu, cu);
    mat_vec(K, tv, cv);
    mat_vec(K, p, cp);
    double rt[9];
    for (int r = 0; r < 3; ++r) {
      rt[3 * r] = cu[r];
      rt[3 * r + 1] = cv[r];
      rt[3 * r + 2] = cp[r];
    }
    const double z = p[2];
    const double center[2] = {cp[0] / std::max(z, 1e-12), cp[1] / std::max(z, 1e-12)};
    // means2d: the centre in NDC, from K p / (K p)_z like projection._project_points.
    const double hz = std::max(cp[2], 1e-12);
    plan.ndc[2 * i] = (float)((2.0 * (cp[0] / hz) + 1.0) / W - 1.0);
    plan.ndc[2 * i + 1] = (float)((2.0 * (cp[1] / hz) + 1.0) / H - 1.0);
    const double n[3] = {R.m[0][2], R.m[1][2], R.m[2][2]};
    const double flip = (n[0] * p[0] + n[1] * p[1] + n[2] * p[2]) > 0 ? -1.0 : 1.0;
    const double o = opacities[i];
    const double rho_cut = 2.0 * std::log(std::max(255.0 * o, 1e-30));
    int32_t* box = &plan.bboxes[4 * i];
    footprint_box(rt, center, rho_cut, W, H, box);
    const bool visible = z > near_plane && z < far_plane && o > (double)ALPHA_MIN && box[0] < box[2] && box[1] < box[3];
    if (!visible) box[0] = box[1] = box[2] = box[3] = 0;
    for (int c = 0; c < 9; ++c) plan.rt[9 * i + c] = (float)rt[c];
    centre_planes(plan, i, rt, center);
    plan.centers[2 * i] = (float)center[0];
    plan.centers[2 * i + 1] = (float)center[1];
    for (int c = 0; c < 3; ++c) plan.normals[3 * i + c] = (float)(flip * n[c]);
    plan.facing[i] = (float)flip;
    plan.rho_cut[i] = (float)rho_cut;
    plan.visible[i] = visible ? 1 : 0;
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
