// Backward compositing: every tile back to front from its last contributing pair, recovering the
// incoming transmittance of each pair from the stored final one (T_k = T_{k+1} / (1 - alpha_k)).
//
// With g_k = dL/dw_k (all outputs folded in), the chain through the transmittances is
//   dL/dalpha_k = T_k g_k - (sum_{l>k} g_l w_l + T_final dL/dT_final) / (1 - alpha_k),
// so one running suffix sum S per pixel suffices. Gradients are summed per (surfel, tile) entry
// in a fixed order and then per surfel over its entries in tile order: no atomics, and the result
// is bit-identical for any number of threads.
#include "raster_plan.h"

#include <algorithm>
#include <memory>
#include <vector>

using namespace mr;

namespace {

struct BwdArgs {
  Frame f;
  const float* packed;
  const int64_t* tile_offsets;
  const int32_t* tile_list;
  const int32_t* tile_entry;
  const float* background;
  const float* state_f;
  const int32_t* state_i;
  const float *g_features, *g_alpha, *g_normal, *g_depth, *g_median, *g_distortion;
  float* partials;     // entries x grad_stride(D)
  float* tile_bg;      // tiles x D
  const uint8_t* entry_rows;
};

// Scratch planes of one tile.
enum : int {
  B_T, B_S, B_A, B_DEPTH, B_B1, B_B2, B_GAL, B_GDA, B_GMED, B_GDIST, B_GN0, B_GN1, B_GN2, B_GF
};

// One entry's rows [r_lo, r_hi), lanes [w0, w0 + WIDTH) of each, into acc (grad_stride(D) x
// WIDTH per-lane sums, then summed over the lanes into out). Rows without a pixel whose last
// contributor is at or behind j are skipped.
template <int DT, int WIDTH>
MR_INLINE void backward_entry(const float* MR_RESTRICT ps, const SurfConst& sc, int D_, float* scratch,
                              const int32_t* iscratch, int32_t j, int x0, int y0, int r_lo, int r_hi, int w0,
                              const int* row_last, float near_plane, float m_coef, float* MR_RESTRICT acc,
                              float* MR_RESTRICT out) {
  const int D = DT > 0 ? DT : D_;
  const int gstride = grad_stride(D);
  float* MR_RESTRICT T = scratch + B_T * TILE_PIX;
  float* MR_RESTRICT S = scratch + B_S * TILE_PIX;
  const float* MR_RESTRICT acc_a = scratch + B_A * TILE_PIX;
  const float* MR_RESTRICT depth = scratch + B_DEPTH * TILE_PIX;
  const float* MR_RESTRICT b1 = scratch + B_B1 * TILE_PIX;
  const float* MR_RESTRICT gal = scratch + B_GAL * TILE_PIX;
  const float* MR_RESTRICT gda = scratch + B_GDA * TILE_PIX;
  const float* MR_RESTRICT gmed = scratch + B_GMED * TILE_PIX;
  const float* MR_RESTRICT gdist = scratch + B_GDIST * TILE_PIX;
  const float* MR_RESTRICT gn0 = scratch + B_GN0 * TILE_PIX;
  const float* MR_RESTRICT gn1 = scratch + B_GN1 * TILE_PIX;
  const float* MR_RESTRICT gn2 = scratch + B_GN2 * TILE_PIX;
  const float* MR_RESTRICT gfeat = scratch + B_GF * TILE_PIX;
  const float* MR_RESTRICT b2 = scratch + B_B2 * TILE_PIX;
  const int32_t* MR_RESTRICT last = iscratch;
  const int32_t* MR_RESTRICT medi = iscratch + TILE_PIX;
  const float n0 = ps[P_N], n1 = ps[P_N + 1], n2 = ps[P_N + 2];
  const float tw0 = sc.tw0, tw1 = sc.tw1;
  const float* MR_RESTRICT fs = ps + P_F;
  // dx as a lane offset from the tile's origin, as in the forward pass (the same bits).
  const float fx0 = (float)x0 - sc.cx, fy0 = (float)y0 - sc.cy;
  std::fill(acc, acc + gstride * WIDTH, 0.0f);
  for (int r = r_lo; r < r_hi; ++r) {
    if (row_last[r] < j) continue;
    const float dy = fy0 + (float)r;
    const int o = r * TILE + w0;
#pragma omp simd
    for (int l = 0; l < WIDTH; ++l) {
      const int q = o + l;
      const float dx = fx0 + (float)(w0 + l);
      const Pair p = eval_pair(sc, dx, dy, near_plane);
      const bool c = p.hit & (j <= last[q]);
      const float inv_one_m = 1.0f / (1.0f - p.alpha);
      const float Tk = T[q] * inv_one_m;
      const float w = c ? p.alpha * Tk : 0.0f;
      const float m = m_coef * (1.0f - near_plane * p.inv_z);
      float g = gal[q] + n0 * gn0[q] + n1 * gn1[q] + n2 * gn2[q] + gda[q] * (p.z - depth[q]) +
                gdist[q] * (m * m * acc_a[q] - 2.0f * m * b1[q] + b2[q]);
      for (int d = 0; d < D; ++d) g += fs[d] * gfeat[d * TILE_PIX + q];
      const float dalpha = Tk * g - S[q] * inv_one_m;
      S[q] = c ? S[q] + g * w : S[q];
      T[q] = c ? Tk : T[q];
      // Distortion: dD/dm_k = 2 w_k (m_k A - B1); dm/dz = m_coef near / z^2.
      const float dmdz = m_coef * near_plane * p.inv_z * p.inv_z;
      float dz = w * gda[q] + gdist[q] * 2.0f * w * (m * acc_a[q] - b1[q]) * dmdz;
      dz += (c & (medi[q] == j)) ? gmed[q] : 0.0f;
      dz = c ? dz : 0.0f;
      // alpha = min(0.99, o G): no gradient where the clamp holds.
      const float da = (c & p.open) ? dalpha : 0.0f;
      const float drho = -0.5f * da * p.alpha;  // d(o exp(-rho/2))/drho = -alpha/2
      // 3D branch: rho = u^2 + v^2, z = u T_w.x + v T_w.y + T_w.z, (u, v) = (q_x, q_y) / q_z,
      // q = dx A + dy B + C.
      const float gu = p.use3 ? 2.0f * drho * p.u + dz * tw0 : 0.0f;
      const float gv = p.use3 ? 2.0f * drho * p.v + dz * tw1 : 0.0f;
      const float dqx = gu * p.inv_qz, dqy = gv * p.inv_qz;
      const float dqz = -(gu * p.u + gv * p.v) * p.inv_qz;
      // Low-pass branch: rho = 2 |(x, y) - c|^2, z = T_w.z.
      const float drho2 = p.use3 ? 0.0f : drho;
      float* MR_RESTRICT ac = acc + l;
      ac[(G_A + 0) * WIDTH] += dx * dqx;
      ac[(G_A + 1) * WIDTH] += dx * dqy;
      ac[(G_A + 2) * WIDTH] += dx * dqz;
      ac[(G_B + 0) * WIDTH] += dy * dqx;
      ac[(G_B + 1) * WIDTH] += dy * dqy;
      ac[(G_B + 2) * WIDTH] += dy * dqz;
      ac[(G_C + 0) * WIDTH] += dqx;
      ac[(G_C + 1) * WIDTH] += dqy;
      ac[(G_C + 2) * WIDTH] += dqz;
      ac[(G_TW + 0) * WIDTH] += p.use3 ? dz * p.u : 0.0f;
      ac[(G_TW + 1) * WIDTH] += p.use3 ? dz * p.v : 0.0f;
      ac[(G_TW + 2) * WIDTH] += dz;
      ac[G_CX * WIDTH] += -2.0f * LOWPASS * drho2 * dx;
      ac[G_CY * WIDTH] += -2.0f * LOWPASS * drho2 * dy;
      ac[G_O * WIDTH] += da * p.gauss;
      ac[(G_N + 0) * WIDTH] += w * gn0[q];
      ac[(G_N + 1) * WIDTH] += w * gn1[q];
      ac[(G_N + 2) * WIDTH] += w * gn2[q];
      for (int d = 0; d < D; ++d) ac[(G_F + d) * WIDTH] += w * gfeat[d * TILE_PIX + q];
    }
  }
  // Lane by lane in order, as the full-width loop would (its other lanes hold zeros): the same
  // bits whichever window the entry used.
  for (int k = 0; k < gstride; ++k) {
    const float* MR_RESTRICT ak = acc + k * WIDTH;
    float sum = 0.0f;
    for (int l = 0; l < WIDTH; ++l) sum += ak[l];
    out[k] = sum;
  }
}

// Scratch of one tile: the planes above (B_GF + D of them); acc: grad_stride(D) x TILE per-lane
// sums of the current entry (horizontally summed once per entry).
template <int DT>
void backward_tile(const BwdArgs& a, int tile, float* scratch, int32_t* iscratch, float* acc) {
  const Frame& f = a.f;
  const int D = DT > 0 ? DT : f.D;
  const int stride = packed_stride(D), gstride = grad_stride(D);
  const int tx = tile % f.tiles_x, ty = tile / f.tiles_x;
  const int x0 = tx * TILE, y0 = ty * TILE;
  const int ncols = std::min(TILE, f.width - x0), nrows = std::min(TILE, f.height - y0);
  const float near_plane = f.near_plane, m_coef = f.m_coef;

  float* plane[B_GF];
  for (int k = 0; k < B_GF; ++k) plane[k] = scratch + k * TILE_PIX;
  float* MR_RESTRICT gfeat = scratch + B_GF * TILE_PIX;
  int32_t* MR_RESTRICT last = iscratch;
  int32_t* MR_RESTRICT medi = iscratch + TILE_PIX;
  std::fill(scratch, scratch + (B_GF + D) * TILE_PIX, 0.0f);
  std::fill(last, last + 2 * TILE_PIX, -1);

  float* bg_part = a.tile_bg + (int64_t)tile * D;
  for (int d = 0; d < D; ++d) bg_part[d] = 0.0f;
  int row_last[TILE];
  int tile_last = -1;
  for (int r = 0; r < TILE; ++r) {
    row_last[r] = -1;
    if (r >= nrows) continue;
    for (int l = 0; l < ncols; ++l) {
      const int q = r * TILE + l;
      const int64_t pix = (int64_t)(y0 + r) * f.width + (x0 + l);
      const float* sf = a.state_f + SF_COUNT * pix;
      const int32_t* si = a.state_i + SI_COUNT * pix;
      const float T = sf[SF_T], acc_a = sf[SF_ALPHA];
      plane[B_T][q] = T;
      plane[B_A][q] = acc_a;
      plane[B_DEPTH][q] = sf[SF_DEPTH];
      plane[B_B1][q] = sf[SF_B1];
      plane[B_B2][q] = sf[SF_B2];
      last[q] = si[SI_LAST];
      medi[q] = si[SI_MEDIAN];
      plane[B_GAL][q] = a.g_alpha[pix];
      // depth = Z / A: dL/dw_k gets (gD / A)(z_k - depth) and dL/dz_k gets w_k gD / A.
      plane[B_GDA][q] = acc_a > 0.0f ? a.g_depth[pix] / acc_a : 0.0f;
      plane[B_GMED][q] = a.g_median[pix];
      plane[B_GDIST][q] = a.g_distortion[pix];
      plane[B_GN0][q] = a.g_normal[3 * pix + 0];
      plane[B_GN1][q] = a.g_normal[3 * pix + 1];
      plane[B_GN2][q] = a.g_normal[3 * pix + 2];
      float s0 = 0.0f;
      for (int d = 0; d < D; ++d) {
        const float g = a.g_features[pix * D + d];
        gfeat[d * TILE_PIX + q] = g;
        s0 += g * a.background[d];
        bg_part[d] += T * g;
      }
      plane[B_S][q] = T * s0;  // T_final dL/dT_final, the background's share of the suffix
      row_last[r] = std::max(row_last[r], (int)last[q]);
    }
    tile_last = std::max(tile_last, row_last[r]);
  }

  const int64_t begin = a.tile_offsets[tile], end = a.tile_offsets[tile + 1];
  // Entries behind every pixel's last contributor get zero partials.
  for (int64_t jj = begin + tile_last + 1; jj < end; ++jj) {
    const int64_t e = a.tile_entry[jj];
    std::fill(a.partials + e * gstride, a.partials + (e + 1) * gstride, 0.0f);
  }

  for (int32_t j = tile_last; j >= 0; --j) {
    if (j >= PREFETCH_AHEAD) prefetch_record(a.packed + (int64_t)a.tile_list[begin + j - PREFETCH_AHEAD] * stride);
    const float* MR_RESTRICT ps = a.packed + (int64_t)a.tile_list[begin + j] * stride;
    float* out = a.partials + (int64_t)a.tile_entry[begin + j] * gstride;
    // The rows the forward pass kept for this entry, trimmed to rows with a pixel this far down
    // its list.
    int r_lo = a.entry_rows[2 * (begin + j)], r_hi = a.entry_rows[2 * (begin + j) + 1];
    while (r_lo < r_hi && row_last[r_lo] < j) ++r_lo;
    while (r_hi > r_lo && row_last[r_hi - 1] < j) --r_hi;
    if (r_lo >= r_hi) {
      std::fill(out, out + gstride, 0.0f);
      continue;
    }
    const SurfConst sc = surf_const(ps);
    const Window win = entry_window(record_box(ps), x0);
    if (win.narrow)
      backward_entry<DT, NARROW>(ps, sc, D, scratch, iscratch, j, x0, y0, r_lo, r_hi, win.w0, row_last,
                                 near_plane, m_coef, acc, out);
    else
      backward_entry<DT, TILE>(ps, sc, D, scratch, iscratch, j, x0, y0, r_lo, r_hi, 0, row_last, near_plane,
                               m_coef, acc, out);
  }
}

using TileFn = void (*)(const BwdArgs&, int, float*, int32_t*, float*);

TileFn pick(int D) {
  switch (D) {
    case 1: return backward_tile<1>;
    case 2: return backward_tile<2>;
    case 3: return backward_tile<3>;
    case 4: return backward_tile<4>;
    case 5: return backward_tile<5>;
    case 6: return backward_tile<6>;
    case 7: return backward_tile<7>;
    case 8: return backward_tile<8>;
    default: return backward_tile<0>;
  }
}


}  // namespace

namespace mr {

void composite_backward(Plan& plan, const OutputGrads& go, const InputGrads& gi) {
  const int D = plan.f.D;
  const int tiles = plan.f.tiles_x * plan.f.tiles_y;
  const int gstride = grad_stride(D);
  // Kept in the (recycled) plan; every entry's partial is written by its tile, so no clearing.
  std::vector<float>& partials = plan.partials;
  std::vector<float>& tile_bg = plan.tile_bg;
  partials.resize((size_t)plan.entry_offsets[plan.M] * gstride);
  tile_bg.resize((size_t)tiles * D);
  BwdArgs a;
  a.f = plan.f;
  a.packed = plan.packed;
  a.tile_offsets = plan.tile_offsets.data();
  a.tile_list = plan.tile_list.data();
  a.tile_entry = plan.tile_entry.data();
  a.background = plan.background.data();
  a.state_f = plan.state_f.data();
  a.state_i = plan.state_i.data();
  a.g_features = go.features;
  a.g_alpha = go.alpha;
  a.g_normal = go.normal;
  a.g_depth = go.depth;
  a.g_median = go.median;
  a.g_distortion = go.distortion;
  a.partials = partials.data();
  a.tile_bg = tile_bg.data();
  a.entry_rows = plan.entry_rows.data();
  const TileFn fn = pick(D);
  StageTimer timer;
#pragma omp parallel num_threads(plan.nthreads)
  {
    std::vector<float> scratch((size_t)(B_GF + D) * TILE_PIX);
    std::vector<int32_t> iscratch(2 * TILE_PIX);
    std::vector<float> acc((size_t)gstride * TILE);
    std::vector<float> g(gstride);
#pragma omp for schedule(dynamic, 1)
    for (int t = 0; t < tiles; ++t) fn(a, t, scratch.data(), iscratch.data(), acc.data());
#pragma omp single nowait
    timer.lap("backward tiles");  // after the loop's barrier; nowait adds none

    // Per surfel: sum its entries in tile order, map dL/d(A, B, C) back to the rows of the ray
    // transform (A = T_v x T_w, B = T_w x T_u, C = T_u x T_v; for L = g . (a x b),
    // dL/da = b x g and dL/db = g x a), then through the projection.
    // Per surfel, in index order and in chunks: sum its entries' partials in tile order (zeros
    // for surfels that are not visible, whose gradients then come out zero), then the
    // projection's backward, vectorised across the chunk.
    SurfelGradChunk chunk;
    const int64_t chunks = (plan.M + kGradChunk - 1) / kGradChunk;
#pragma omp for schedule(dynamic, 16)
    for (int64_t ci = 0; ci < chunks; ++ci) {
      const int64_t i0 = ci * kGradChunk;
      const int n_in = (int)std::min<int64_t>(kGradChunk, plan.M - i0);
      for (int t = 0; t < n_in; ++t) {
        const int64_t i = i0 + t;
        std::fill(g.begin(), g.end(), 0.0f);
        for (int64_t e = plan.entry_offsets[i]; e < plan.entry_offsets[i + 1]; ++e) {
          const float* pe = a.partials + e * gstride;
          for (int k = 0; k < gstride; ++k) g[k] += pe[k];
        }
        for (int k = 0; k < G_F; ++k) chunk.sums[k][t] = g[k];
        gi.opacities[i] = g[G_O];
        for (int d = 0; d < D; ++d) gi.features[(int64_t)D * i + d] = g[G_F + d];
      }
      project_backward_chunk(plan, i0, n_in, chunk);
      for (int t = 0; t < n_in; ++t) {
        const int64_t i = i0 + t;
        for (int c = 0; c < 3; ++c) gi.means[3 * i + c] = chunk.out[c][t];
        for (int c = 0; c < 4; ++c) gi.quats[4 * i + c] = chunk.out[3 + c][t];
        for (int c = 0; c < 2; ++c) gi.scales[2 * i + c] = chunk.out[7 + c][t];
        for (int c = 0; c < 2; ++c) gi.means2d[2 * i + c] = chunk.out[9 + c][t];
      }
    }
  }
  timer.lap("backward per surfel");
  for (int d = 0; d < D; ++d) {
    float sum = 0.0f;
    for (int t = 0; t < tiles; ++t) sum += tile_bg[(size_t)t * D + d];
    gi.background[d] = sum;
  }
}

}  // namespace mr
