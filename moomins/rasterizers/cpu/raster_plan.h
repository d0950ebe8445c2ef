// The state of one rasterisation, shared by the projection, binning, forward and backward passes.
//
// Python holds a Plan through an opaque handle from mr_plan_create and frees it with
// mr_plan_free; everything the backward pass needs lives here, so the C ABI stays small.
#pragma once

#include "raster_common.h"

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <vector>

namespace mr {

// Stage timing printed to stderr when MOOMINS_CPU_TIMING is set (development aid; wall clock).
struct StageTimer {
  bool on;
  std::chrono::steady_clock::time_point last;
  StageTimer() : on(std::getenv("MOOMINS_CPU_TIMING") != nullptr), last(std::chrono::steady_clock::now()) {}
  void lap(const char* name) {
    if (!on) return;
    const auto now = std::chrono::steady_clock::now();
    std::fprintf(stderr, "  [cpu raster] %-22s %8.2f ms\n", name, std::chrono::duration<double, std::milli>(now - last).count());
    last = now;
  }
};

struct Plan {
  Frame f;
  int64_t M = 0;  // surfels given
  int64_t n = 0;  // visible surfels
  int nthreads = 1;
  double K[9];

  // Inputs the backward pass needs (float32 copies, M rows).
  std::vector<float> means, quats, scales;

  // Projection (M rows), as moomins/rasterizers/projection.py defines it.
  std::vector<float> rt;       // M x 9: rows T_u, T_v, T_w of K [s_u t_u, s_v t_v, p]
  std::vector<float> centers;  // M x 2: projected centres, pixels
  std::vector<float> ndc;      // M x 2: the same in NDC (the value of means2d)
  std::vector<float> normals;  // M x 3: camera-facing unit normals
  std::vector<float> facing;   // M: +1 or -1, the flip applied to t_u x t_v
  std::vector<float> rho_cut;  // M: 2 ln(255 o)
  std::vector<float> planes;   // M x 9: k A, k B, k C of the centre-relative expansion (raster_common.h)
  std::vector<float> kscale;   // M: k
  std::vector<float> huv;      // M x 6: H_u = c_x T_w - T_u, H_v = c_y T_w - T_v (c the float32 centre)
  std::vector<int32_t> bboxes; // M x 4: footprint boxes x0, y0, x1, y1 (exclusive), clipped
  std::vector<uint8_t> visible;

  // Compositing order and bins (n visible surfels, index s in compositing order).
  std::vector<int64_t> sel;             // n: original index of the s-th surfel
  std::vector<int32_t> sboxes;          // n x 4: the boxes again, in s order, for binning
  std::vector<int64_t> sentry;          // n: entry_offsets[sel[s]]
  // Records are stored by slot, not by s: grouped by the first tile of their box (row-major), in
  // s order inside a group. A tile's list (s order) then reads its own group front to back and a
  // few neighbours' groups sparsely, instead of one record at random per entry from all over the
  // array (in s order, depth order, a tile's surfels are spread over every instance's records).
  std::vector<int32_t> slot;            // n: where the s-th surfel's record is
  std::vector<int32_t> slot_of;         // M: the same by original index (undefined if not visible)
  std::vector<float> packed_storage;    // backs `packed` (64-byte aligned inside it)
  float* packed = nullptr;              // n x packed_stride(D), by slot
  // Entries (one surfel in one tile) are numbered by original index, surfel-major: surfel i owns
  // [entry_offsets[i], entry_offsets[i+1]), one per tile of its box in row-major tile order.
  // The backward pass sums each surfel's partials in that fixed order (thread-count independent)
  // and, numbered by i, reads them sequentially alongside the other per-surfel arrays.
  std::vector<int64_t> entry_offsets;   // M + 1
  std::vector<int64_t> tile_offsets;    // tiles + 1
  // Per tile in compositing order: the record's slot and the entry's index (int32: entries are
  // far fewer than 2^31, whose partials alone would need ~190 GB).
  std::vector<int32_t> tile_list;       // entries: slot
  std::vector<int32_t> tile_entry;      // entries: entry index

  // Left by the forward pass.
  std::vector<float> background;  // D
  std::vector<float> state_f;     // pixels x SF_COUNT
  std::vector<int32_t> state_i;   // pixels x SI_COUNT
  std::vector<uint8_t> entry_rows;  // 2 per tile-list slot: rows [r_lo, r_hi) the forward kept
  int64_t n_pairs = 0;

  // Scratch of the backward pass, kept with the plan so that its capacity is reused.
  std::vector<float> partials;  // entries x grad_stride(D)
  std::vector<float> tile_bg;   // tiles x D
};

// Plans are recycled (raster_api.cpp): every vector above keeps its capacity from one call to the
// next, so a training loop does not page-fault ~50 MB of fresh memory in at every step.
Plan* acquire_plan();
void release_plan(Plan* plan);
void clear_pool();

// raster_project.cpp
void project_all(Plan& plan, const float* opacities);
void sort_visible(Plan& plan);
// The projection's backward for a chunk of surfels [i0, i0 + n): from the summed per-entry
// partials (sums, the G_* layout of raster_common.h up to G_F) to dL/d(means (out 0-2), quats
// (3-6), scales (7-8)) and the means2d signal (9-10).
constexpr int kGradChunk = 64;
struct SurfelGradChunk {
  double sums[G_F][kGradChunk];
  float out[11][kGradChunk];
};
void project_backward_chunk(const Plan& plan, int64_t i0, int n, SurfelGradChunk& chunk);

// raster_prepare.cpp
void pack_and_bin(Plan& plan, const float* opacities, const float* features);

// raster_forward.cpp / raster_backward.cpp
int64_t composite_forward(Plan& plan, float* out_features, float* out_alpha, float* out_normal,
                          float* out_depth, float* out_median, float* out_distortion);
struct OutputGrads {
  const float *features, *alpha, *normal, *depth, *median, *distortion;
};
struct InputGrads {
  float *means, *quats, *scales, *opacities, *features, *background, *means2d;
};
void composite_backward(Plan& plan, const OutputGrads& go, const InputGrads& gi);

}  // namespace mr
