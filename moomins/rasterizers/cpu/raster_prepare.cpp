// Packing and binning: the per-surfel records in compositing order and the per-tile surfel lists.
//
// Entries (one surfel in one tile) are numbered as raster_plan.h describes (entry_offsets).
#include "raster_plan.h"

#include <algorithm>

namespace mr {

namespace {

// Chunks of the binning's counting sort (a constant, so the work split never depends on threads).
constexpr int kBinChunks = 8;
// How far ahead the gathers and scatters of random rows prefetch.
constexpr int kGatherAhead = 16, kScatterAhead = 8;
// Records of this many floats (D <= 7) are assembled whole and copied in one go.
constexpr int kRecordStride = 32;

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
  // In s order, gathering what the binning reads (prefetched: i = sel[s] jumps at random).
  plan.sboxes.resize(4 * n);
  plan.sentry.resize(n);
#pragma omp parallel for schedule(dynamic, 4096) num_threads(plan.nthreads)
  for (int64_t s = 0; s < n; ++s) {
    if (s + kGatherAhead < n) {
      MR_PREFETCH(&plan.bboxes[4 * plan.sel[s + kGatherAhead]]);
      MR_PREFETCH(&plan.entry_offsets[plan.sel[s + kGatherAhead]]);
    }
    const int64_t i = plan.sel[s];
    for (int c = 0; c < 4; ++c) plan.sboxes[4 * s + c] = plan.bboxes[4 * i + c];
    plan.sentry[s] = plan.entry_offsets[i];
  }
  // Slots: a stable counting sort of s by the first tile of its box (raster_plan.h), also
  // scattered by i for the packing below.
  const int tx_count = plan.f.tiles_x;
  plan.slot.resize(n);
  plan.slot_of.resize(plan.M);
  {
    std::vector<int64_t> cursor((size_t)tiles + 1, 0);
    for (int64_t s = 0; s < n; ++s) cursor[(plan.sboxes[4 * s + 1] / TILE) * tx_count + plan.sboxes[4 * s] / TILE + 1] += 1;
    for (int t = 0; t < tiles; ++t) cursor[t + 1] += cursor[t];
    for (int64_t s = 0; s < n; ++s) {
      const int32_t p = (int32_t)cursor[(plan.sboxes[4 * s + 1] / TILE) * tx_count + plan.sboxes[4 * s] / TILE]++;
      plan.slot[s] = p;
      plan.slot_of[plan.sel[s]] = p;
    }
  }

  // In index order, scattering to slots: the reads (a dozen arrays) stay sequential and only the
  // record is written at a random place: assembled in registers and stored whole (a few vector
  // stores instead of ~30 scalar ones, which filled the store buffer with misses), its lines
  // prefetched for writing a few surfels ahead (65 -> 19 ms for 400k surfels on one thread).
#pragma omp parallel for schedule(dynamic, 1024) num_threads(plan.nthreads)
  for (int64_t i = 0; i < plan.M; ++i) {
    if (i + kScatterAhead < plan.M && plan.visible[i + kScatterAhead]) {
      float* ahead = &plan.packed[(int64_t)plan.slot_of[i + kScatterAhead] * stride];
      MR_PREFETCH_W(ahead);
      MR_PREFETCH_W(ahead + 16);
    }
    if (!plan.visible[i]) continue;
    const float* tw = &plan.rt[9 * i + 6];
    auto fill = [&](float* rec) {
      for (int c = 0; c < 9; ++c) rec[P_A + c] = plan.planes[9 * i + c];
      for (int c = 0; c < 3; ++c) rec[P_TW + c] = tw[c];
      rec[P_CX] = plan.centers[2 * i];
      rec[P_CY] = plan.centers[2 * i + 1];
      rec[P_O] = opacities[i];
      // The exact test is alpha >= 1/255 after the exp; this wider cut only skips the hopeless.
      rec[P_CUT] = plan.rho_cut[i] * (1.0f + 1e-4f) + 1e-4f;
      rec[P_INVZC] = 1.0f / tw[2];
      for (int c = 0; c < 3; ++c) rec[P_N + c] = plan.normals[3 * i + c];
      for (int d = 0; d < D; ++d) rec[P_F + d] = features[(int64_t)D * i + d];
      for (int c = 0; c < 4; ++c) rec[P_BOX + c] = (float)plan.bboxes[4 * i + c];
    };
    float* ps = &plan.packed[(int64_t)plan.slot_of[i] * stride];
    if (stride == kRecordStride) {
      alignas(64) float rec[kRecordStride] = {};
      fill(rec);
      std::memcpy(ps, rec, sizeof(rec));
    } else {
      fill(ps);  // D > 7: longer records, written field by field
    }
  }

  // A stable counting sort of the entries by tile, so that each tile lists its surfels in
  // compositing order. In parallel over a fixed number of contiguous chunks of s: chunk c's
  // entries of a tile go after those of chunks < c, so each list stays in s order (and the
  // result is the same for any thread count).
  const int chunks = kBinChunks;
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
  plan.tile_entry.resize(running);
#pragma omp parallel for schedule(dynamic, 1) num_threads(plan.nthreads)
  for (int c = 0; c < chunks; ++c) {
    int64_t* cursor = counts.data() + (size_t)c * tiles;
    for (int64_t s = n * c / chunks; s < n * (c + 1) / chunks; ++s) {
      const TileRange r = tile_range(&plan.sboxes[4 * s]);
      const int32_t p = plan.slot[s];
      int64_t e = plan.sentry[s];  // the box's tiles in row-major order
      for (int ty = r.ty0; ty <= r.ty1; ++ty)
        for (int tx = r.tx0; tx <= r.tx1; ++tx, ++e) {
          const int64_t k = cursor[ty * tx_count + tx]++;
          plan.tile_list[k] = p;
          plan.tile_entry[k] = (int32_t)e;
        }
    }
  }
}

}  // namespace mr
