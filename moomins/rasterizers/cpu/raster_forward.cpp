// Forward compositing: every tile front to back over its surfel list, one SIMD loop per tile row.
//
// Per pixel it keeps the running transmittance and sums of the contract (features, alpha, normal,
// depth, median, distortion) and leaves for the backward pass only the final transmittance, a few
// sums and two indices: the backward pass re-traverses the same list instead of storing pairs.
#include "raster_plan.h"

#include <algorithm>
#include <vector>

using namespace mr;

namespace {

struct FwdArgs {
  Frame f;
  const float* packed;
  const int64_t* tile_offsets;
  const int32_t* tile_list;
  const float* background;
  float *out_features, *out_alpha, *out_normal, *out_depth, *out_median, *out_distortion;
  float* state_f;
  int32_t* state_i;
  uint8_t* entry_rows;  // per tile-list slot: the trimmed rows [r_lo, r_hi) of that entry
};

// Scratch planes of one tile (structure of arrays: plane[pixel], pixel = row * TILE + lane).
enum : int { F_T, F_DONE, F_A, F_N0, F_N1, F_N2, F_Z, F_MED, F_B1, F_B2, F_DIST, F_FEAT };

// One entry's rows [r_lo, r_hi), lanes [w0, w0 + WIDTH) of each. Rows whose lanes have all
// stopped are skipped (behind the opaque front of an object: about a quarter of the rows of small
// surfels). Returns the live pairs evaluated; *stopped gets the pixels that stopped.
template <int DT, int WIDTH>
MR_INLINE int64_t composite_entry(const float* MR_RESTRICT ps, const SurfConst& sc, int D_, float* scratch,
                                  int32_t* iscratch, int32_t j, int x0, int y0, int r_lo, int r_hi, int w0,
                                  float near_plane, float m_coef, int* stopped) {
  const int D = DT > 0 ? DT : D_;
  float* MR_RESTRICT T = scratch + F_T * TILE_PIX;
  float* MR_RESTRICT done = scratch + F_DONE * TILE_PIX;
  float* MR_RESTRICT acc_a = scratch + F_A * TILE_PIX;
  float* MR_RESTRICT acc_n0 = scratch + F_N0 * TILE_PIX;
  float* MR_RESTRICT acc_n1 = scratch + F_N1 * TILE_PIX;
  float* MR_RESTRICT acc_n2 = scratch + F_N2 * TILE_PIX;
  float* MR_RESTRICT acc_z = scratch + F_Z * TILE_PIX;
  float* MR_RESTRICT med = scratch + F_MED * TILE_PIX;
  float* MR_RESTRICT b1 = scratch + F_B1 * TILE_PIX;
  float* MR_RESTRICT b2 = scratch + F_B2 * TILE_PIX;
  float* MR_RESTRICT dist = scratch + F_DIST * TILE_PIX;
  float* MR_RESTRICT feat = scratch + F_FEAT * TILE_PIX;
  int32_t* MR_RESTRICT last = iscratch;
  int32_t* MR_RESTRICT medi = iscratch + TILE_PIX;
  const float n0 = ps[P_N], n1 = ps[P_N + 1], n2 = ps[P_N + 2];
  const float* MR_RESTRICT fs = ps + P_F;
  // dx as a lane offset from the tile's origin, whatever the window: the same bits in every pass.
  const float fx0 = (float)x0 - sc.cx, fy0 = (float)y0 - sc.cy;
  int32_t stops[WIDTH] = {0}, evals[WIDTH] = {0};  // per lane, summed once per entry
  for (int r = r_lo; r < r_hi; ++r) {
    const int o = r * TILE + w0;
    int live = 0;
#pragma omp simd reduction(| : live)
    for (int l = 0; l < WIDTH; ++l) live |= done[o + l] == 0.0f ? 1 : 0;
    if (!live) continue;
    const float dy = fy0 + (float)r;
#pragma omp simd
    for (int l = 0; l < WIDTH; ++l) {
      const int q = o + l;
      const Pair p = eval_pair(sc, fx0 + (float)(w0 + l), dy, near_plane);
      const bool is_live = done[q] == 0.0f;
      evals[l] += is_live ? 1 : 0;
      const bool hit = is_live & p.hit;
      const float Tp = T[q];
      const float Tn = Tp * (1.0f - p.alpha);
      const bool stop = hit & (Tn < T_STOP);
      const bool take = hit & !stop;
      stops[l] += stop ? 1 : 0;
      done[q] = stop ? 1.0f : done[q];
      const float w = take ? p.alpha * Tp : 0.0f;
      const float m = take ? m_coef * (1.0f - near_plane * p.inv_z) : 0.0f;
      const float z = take ? p.z : 0.0f;
      // One-pass distortion (2DGS): w_k (m_k^2 A + B2 - 2 m_k B1) with the sums before k.
      dist[q] += w * (m * m * acc_a[q] + b2[q] - 2.0f * m * b1[q]);
      acc_a[q] += w;
      b1[q] += w * m;
      b2[q] += w * m * m;
      const bool is_med = take & (Tp > MEDIAN_T);
      med[q] = is_med ? z : med[q];
      medi[q] = is_med ? j : medi[q];
      last[q] = take ? j : last[q];
      acc_n0[q] += w * n0;
      acc_n1[q] += w * n1;
      acc_n2[q] += w * n2;
      acc_z[q] += w * z;
      T[q] = take ? Tn : Tp;
      for (int d = 0; d < D; ++d) feat[d * TILE_PIX + q] += w * fs[d];
    }
  }
  int stop_sum = 0, eval_sum = 0;
  for (int l = 0; l < WIDTH; ++l) {
    stop_sum += stops[l];
    eval_sum += evals[l];
  }
  *stopped = stop_sum;
  return eval_sum;
}

template <int DT>
int64_t forward_tile(const FwdArgs& a, int tile, float* scratch, int32_t* iscratch) {
  const Frame& f = a.f;
  const int D = DT > 0 ? DT : f.D;
  const int stride = packed_stride(D);
  const int tx = tile % f.tiles_x, ty = tile / f.tiles_x;
  const int x0 = tx * TILE, y0 = ty * TILE;
  const int ncols = std::min(TILE, f.width - x0), nrows = std::min(TILE, f.height - y0);
  const float near_plane = f.near_plane, m_coef = f.m_coef;

  float* plane[F_FEAT];
  for (int k = 0; k < F_FEAT; ++k) plane[k] = scratch + k * TILE_PIX;
  float* feat = scratch + F_FEAT * TILE_PIX;
  int32_t* last = iscratch;
  int32_t* medi = iscratch + TILE_PIX;
  for (int k = 0; k < F_FEAT + D; ++k) std::fill(scratch + k * TILE_PIX, scratch + (k + 1) * TILE_PIX, 0.0f);
  std::fill(plane[F_T], plane[F_T] + TILE_PIX, 1.0f);
  std::fill(last, last + 2 * TILE_PIX, -1);
  // Lanes right of the image and rows below it start finished, so they never contribute.
  for (int r = 0; r < TILE; ++r)
    for (int l = 0; l < TILE; ++l) plane[F_DONE][r * TILE + l] = (r < nrows && l < ncols) ? 0.0f : 1.0f;
  int alive = ncols * nrows;
  int64_t pairs = 0;

  const int64_t begin = a.tile_offsets[tile], end = a.tile_offsets[tile + 1];
  for (int64_t jj = begin; jj < end && alive > 0; ++jj) {
    const int32_t j = (int32_t)(jj - begin);
    if (jj + PREFETCH_AHEAD < end) prefetch_record(a.packed + (int64_t)a.tile_list[jj + PREFETCH_AHEAD] * stride);
    const float* MR_RESTRICT ps = a.packed + (int64_t)a.tile_list[jj] * stride;
    const Box box = record_box(ps);
    const SurfConst sc = surf_const(ps);
    const Window win = entry_window(box, x0);
    // The rows the footprint box reaches, trimmed to those the footprint may hit in this tile;
    // kept for the backward pass, which visits the same entries.
    int r_lo = std::max(box.y0, y0) - y0, r_hi = std::min(box.y1, y0 + nrows) - y0;
    if (win.narrow)
      trim_rows<NARROW>(sc, x0 + win.w0, y0, r_lo, r_hi);
    else
      trim_rows<TILE>(sc, x0, y0, r_lo, r_hi);
    a.entry_rows[2 * jj] = (uint8_t)r_lo;
    a.entry_rows[2 * jj + 1] = (uint8_t)std::max(r_lo, r_hi);
    if (r_lo >= r_hi) continue;
    int stopped = 0;
    if (win.narrow)
      pairs += composite_entry<DT, NARROW>(ps, sc, D, scratch, iscratch, j, x0, y0, r_lo, r_hi, win.w0,
                                           near_plane, m_coef, &stopped);
    else
      pairs += composite_entry<DT, TILE>(ps, sc, D, scratch, iscratch, j, x0, y0, r_lo, r_hi, 0, near_plane,
                                         m_coef, &stopped);
    alive -= stopped;
  }

  // Write back the tile.
  const int D_ = D;
  for (int r = 0; r < nrows; ++r) {
    for (int l = 0; l < ncols; ++l) {
      const int q = r * TILE + l;
      const int64_t pix = (int64_t)(y0 + r) * f.width + (x0 + l);
      const float T = plane[F_T][q], acc = plane[F_A][q];
      for (int d = 0; d < D_; ++d)
        a.out_features[pix * D_ + d] = feat[d * TILE_PIX + q] + T * a.background[d];
      a.out_alpha[pix] = acc;
      a.out_normal[3 * pix + 0] = plane[F_N0][q];
      a.out_normal[3 * pix + 1] = plane[F_N1][q];
      a.out_normal[3 * pix + 2] = plane[F_N2][q];
      const float depth = acc > 0.0f ? plane[F_Z][q] / acc : 0.0f;
      a.out_depth[pix] = depth;
      a.out_median[pix] = plane[F_MED][q];
      a.out_distortion[pix] = plane[F_DIST][q];
      float* sf = a.state_f + SF_COUNT * pix;
      sf[SF_T] = T;
      sf[SF_ALPHA] = acc;
      sf[SF_DEPTH] = depth;
      sf[SF_B1] = plane[F_B1][q];
      sf[SF_B2] = plane[F_B2][q];
      int32_t* si = a.state_i + SI_COUNT * pix;
      si[SI_LAST] = last[q];
      si[SI_MEDIAN] = medi[q];
    }
  }
  return pairs;
}

using TileFn = int64_t (*)(const FwdArgs&, int, float*, int32_t*);

TileFn pick(int D) {
  switch (D) {
    case 1: return forward_tile<1>;
    case 2: return forward_tile<2>;
    case 3: return forward_tile<3>;
    case 4: return forward_tile<4>;
    case 5: return forward_tile<5>;
    case 6: return forward_tile<6>;
    case 7: return forward_tile<7>;
    case 8: return forward_tile<8>;
    default: return forward_tile<0>;
  }
}

}  // namespace

namespace mr {

// Composites all tiles; returns the number of pixel-surfel pairs evaluated (live pixels only).
int64_t composite_forward(Plan& plan, float* out_features, float* out_alpha, float* out_normal,
                          float* out_depth, float* out_median, float* out_distortion) {
  const int D = plan.f.D;
  const int64_t pixels = (int64_t)plan.f.width * plan.f.height;
  plan.state_f.resize(pixels * SF_COUNT);
  plan.state_i.resize(pixels * SI_COUNT);
  FwdArgs a;
  a.f = plan.f;
  a.packed = plan.packed;
  a.tile_offsets = plan.tile_offsets.data();
  a.tile_list = plan.tile_list.data();
  a.background = plan.background.data();
  a.out_features = out_features;
  a.out_alpha = out_alpha;
  a.out_normal = out_normal;
  a.out_depth = out_depth;
  a.out_median = out_median;
  a.out_distortion = out_distortion;
  a.state_f = plan.state_f.data();
  a.state_i = plan.state_i.data();
  plan.entry_rows.resize(2 * plan.tile_list.size());
  a.entry_rows = plan.entry_rows.data();
  const int tiles = a.f.tiles_x * a.f.tiles_y;
  const TileFn fn = pick(D);
  int64_t pairs = 0;
#pragma omp parallel num_threads(plan.nthreads) reduction(+ : pairs)
  {
    std::vector<float> scratch((size_t)(F_FEAT + D) * TILE_PIX);
    std::vector<int32_t> iscratch(2 * TILE_PIX);
    // Each tile's result depends on that tile alone, so dynamic scheduling stays deterministic.
#pragma omp for schedule(dynamic, 1)
    for (int t = 0; t < tiles; ++t) pairs += fn(a, t, scratch.data(), iscratch.data());
  }
  plan.n_pairs = pairs;
  return pairs;
}

}  // namespace mr
