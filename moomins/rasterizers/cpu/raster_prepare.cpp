// Packing and binning: the per-surfel records in compositing order and the per-tile surfel lists.
//
// Entries (one surfel in one tile) are numbered as raster_plan.h describes (entry_offsets).
#include "raster_plan.h"

#include <algorithm>

namespace mr {

namespace {

// Chunks of the binning's counting sort (a constant, so the work split never depends on threads).
constexpr int kBinChunks = 8;

struct TileRange {
  int tx0, ty0, tx1, ty1;  // inclusive tile range of a non-empty pixel box
};

MR_INLINE TileRange tile_range(const int32_t* box) {
  return {box[0] / TILE, box[1] / TILE, (box[2] - 1) / TILE, (box[3] - 1) / TILE};
}

MR_INLINE TileRange tile_range(const Box& b) {
  return {b.x0 / TILE, b.y0 / TILE, (b.x1 - 1) / TILE, (b.y1 - 1) / TILE};
}

}  // namespace

void pack_and_bin(Plan& plan, const float* opacities, const float* features) {
  const int64_t n = plan.n;
  const int D = plan.f.D;
  const int stride = packed_stride(D);
  const int tiles = plan.f.tiles_x * plan.f.tiles_y;
  plan.packed_storage.resize((size_t)n * stride + 16);  // every used float is written below
  const uintptr_t base = reinterpret_cast<uintptr_t>(plan.packed_storage.data());
  plan.packed = plan.packed_storage.data() + ((64 - base % 64) % 64) / sizeof(float);
  plan.rank.resize(plan.M);
  for (int64_t s = 0; s < n; ++s) plan.rank[plan.sel[s]] = s;
  plan.entry_offsets.resize(plan.M + 1);
  plan.entry_offsets[0] = 0;
  for (int64_t i = 0; i < plan.M; ++i) {
    int64_t count = 0;
    if (plan.visible[i]) {
      const TileRange r = tile_range(&plan.bboxes[4 * i]);
      count = (int64_t)(r.tx1 - r.tx0 + 1) * (r.ty1 - r.ty0 + 1);
    }
    plan.entry_offsets[i + 1] = plan.entry_offsets[i] + count;
  }
  plan.entry_base.resize(n);
  plan.sboxes.resize(4 * n);

  // In index order, scattering to compositing order: the reads (a dozen arrays) stay
  // sequential and only the packed record is written at a random place.
#pragma omp parallel for schedule(dynamic, 1024) num_threads(plan.nthreads)
  for (int64_t i = 0; i < plan.M; ++i) {
    if (!plan.visible[i]) continue;
    const int64_t s = plan.rank[i];
    plan.entry_base[s] = plan.entry_offsets[i];
    const float* tw = &plan.rt[9 * i + 6];
    float* ps = &plan.packed[s * stride];
    for (int c = 0; c < 9; ++c) ps[P_A + c] = plan.planes[9 * i + c];
    ps[P_K] = plan.kscale[i];
    for (int c = 0; c < 3; ++c) ps[P_TW + c] = tw[c];
    ps[P_CX] = plan.centers[2 * i];
    ps[P_CY] = plan.centers[2 * i + 1];
    ps[P_O] = opacities[i];
    // The exact test is alpha >= 1/255 after the exp; this wider cut only skips the hopeless.
    ps[P_CUT] = plan.rho_cut[i] * (1.0f + 1e-4f) + 1e-4f;
    ps[P_INVZC] = 1.0f / tw[2];
    for (int c = 0; c < 3; ++c) ps[P_N + c] = plan.normals[3 * i + c];
    for (int d = 0; d < D; ++d) ps[P_F + d] = features[(int64_t)D * i + d];
    for (int c = 0; c < 4; ++c) {
      ps[P_BOX + c] = (float)plan.bboxes[4 * i + c];
      plan.sboxes[4 * s + c] = plan.bboxes[4 * i + c];
    }
  }

  // A stable counting sort of the entries by tile, so that each tile lists its surfels in
  // compositing order. In parallel over a fixed number of contiguous chunks of s: chunk c's
  // entries of a tile go after those of chunks < c, so each list stays in s order (and the
  // result is the same for any thread count).
  const int chunks = kBinChunks;
  const int tx_count = plan.f.tiles_x;
  std::vector<int64_t> counts((size_t)chunks * tiles, 0);  // [chunk][tile]
#pragma omp parallel for schedule(dynamic, 1) num_threads(plan.nthreads)
  for (int c = 0; c < chunks; ++c) {
    int64_t* row = counts.data() + (size_t)c * tiles;
    for (int64_t s = n * c / chunks; s < n * (c + 1) / chunks; ++s) {
      const TileRange r = tile_range(&plan.sboxes[4 * s]);
      for (int ty = r.ty0; ty <= r.ty1; ++ty)
        for (int tx = r.tx0; tx <= r.tx1; ++tx) row[ty * tx_count + tx] += 1;
    }
  }
  // Offsets: tile-major, then chunk.
  plan.tile_offsets.assign((size_t)tiles + 1, 0);
  int64_t running = 0;
  for (int t = 0; t < tiles; ++t) {
    plan.tile_offsets[t] = running;
    for (int c = 0; c < chunks; ++c) {
      const int64_t k = counts[(size_t)c * tiles + t];
      counts[(size_t)c * tiles + t] = running;  // becomes chunk c's cursor in tile t
      running += k;
    }
  }
  plan.tile_offsets[tiles] = running;
  plan.tile_list.resize(running);
#pragma omp parallel for schedule(dynamic, 1) num_threads(plan.nthreads)
  for (int c = 0; c < chunks; ++c) {
    int64_t* cursor = counts.data() + (size_t)c * tiles;
    for (int64_t s = n * c / chunks; s < n * (c + 1) / chunks; ++s) {
      const TileRange r = tile_range(&plan.sboxes[4 * s]);
      for (int ty = r.ty0; ty <= r.ty1; ++ty)
        for (int tx = r.tx0; tx <= r.tx1; ++tx) plan.tile_list[cursor[ty * tx_count + tx]++] = (int32_t)s;
    }
  }
}

}  // namespace mr
