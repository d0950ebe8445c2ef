// The C ABI of the library (called through ctypes from function.py; signatures in abi.py).
//
// A call sequence: mr_plan_create (projection, order, binning) -> mr_plan_get (visible, means2d
// values, ...) -> mr_plan_forward -> mr_plan_backward (any number of times) -> mr_plan_free.
// No C++ exception crosses the ABI: failures return null / non-zero.
#include "raster_plan.h"

#include <mutex>
#include <new>

namespace mr {

namespace {
std::mutex pool_mutex;
std::vector<Plan*> pool;  // at most kPoolSize idle plans
constexpr size_t kPoolSize = 2;
}  // namespace

Plan* acquire_plan() {
  {
    std::lock_guard<std::mutex> lock(pool_mutex);
    if (!pool.empty()) {
      Plan* plan = pool.back();
      pool.pop_back();
      return plan;
    }
  }
  return new Plan();
}

void release_plan(Plan* plan) {
  if (plan == nullptr) return;
  {
    std::lock_guard<std::mutex> lock(pool_mutex);
    if (pool.size() < kPoolSize) {
      pool.push_back(plan);
      return;
    }
  }
  delete plan;
}

void clear_pool() {
  std::vector<Plan*> idle;
  {
    std::lock_guard<std::mutex> lock(pool_mutex);
    idle.swap(pool);
  }
  for (Plan* plan : idle) delete plan;
}

}  // namespace mr

using namespace mr;

extern "C" {

void* mr_plan_create(int64_t M, int D, int width, int height, double near_plane, double far_plane,
                     const double* K, const float* means, const float* quats, const float* scales,
                     const float* opacities, const float* features, const float* background,
                     int nthreads) {
  Plan* plan = nullptr;
  try {
    plan = acquire_plan();
    plan->f = make_frame(width, height, D, near_plane, far_plane);
    plan->M = M;
    plan->n = 0;
    plan->n_pairs = 0;
    plan->nthreads = nthreads > 0 ? nthreads : 1;
    for (int c = 0; c < 9; ++c) plan->K[c] = K[c];
    plan->means.assign(means, means + 3 * M);
    plan->quats.assign(quats, quats + 4 * M);
    plan->scales.assign(scales, scales + 2 * M);
    plan->background.assign(background, background + D);
    StageTimer timer;
    timer.lap("copy inputs");
    project_all(*plan, opacities);
    timer.lap("project");
    sort_visible(*plan);
    timer.lap("sort");
    pack_and_bin(*plan, opacities, features);
    timer.lap("pack + bin");
    return plan;
  } catch (...) {
    delete plan;
    return nullptr;
  }
}

void mr_plan_free(void* handle) { release_plan(static_cast<Plan*>(handle)); }

// Frees the recycled plans (their memory), e.g. after a large scene.
void mr_pool_clear() { clear_pool(); }

// Sizes: 0 visible surfels n, 1 entries (surfel-tile pairs), 2 pairs evaluated by the forward pass.
int64_t mr_plan_count(void* handle, int what) {
  const Plan& plan = *static_cast<Plan*>(handle);
  switch (what) {
    case 0: return plan.n;
    case 1: return plan.entry_offsets.empty() ? 0 : plan.entry_offsets.back();
    case 2: return plan.n_pairs;
    default: return -1;
  }
}

// Copies one array of the plan into out: 0 visible (M uint8), 1 means2d values (M x 2 float),
// 2 centres (M x 2), 3 ray transforms (M x 9), 4 normals (M x 3), 5 rho_cut (M),
// 6 footprint boxes (M x 4 int32), 7 compositing order (n int64). Returns 0, or 1 for a bad id.
int mr_plan_get(void* handle, int what, void* out) {
  const Plan& plan = *static_cast<Plan*>(handle);
  auto copy = [out](const auto& v) { std::memcpy(out, v.data(), v.size() * sizeof(v[0])); };
  switch (what) {
    case 0: copy(plan.visible); return 0;
    case 1: copy(plan.ndc); return 0;
    case 2: copy(plan.centers); return 0;
    case 3: copy(plan.rt); return 0;
    case 4: copy(plan.normals); return 0;
    case 5: copy(plan.rho_cut); return 0;
    case 6: copy(plan.bboxes); return 0;
    case 7: copy(plan.sel); return 0;
    default: return 1;
  }
}

// Returns 0, or 1 when memory ran out.
int mr_plan_forward(void* handle, float* out_features, float* out_alpha, float* out_normal,
                    float* out_depth, float* out_median, float* out_distortion) {
  try {
    StageTimer timer;
    composite_forward(*static_cast<Plan*>(handle), out_features, out_alpha, out_normal, out_depth,
                      out_median, out_distortion);
    timer.lap("forward");
    return 0;
  } catch (...) {
    return 1;
  }
}

// Output gradients in (images as the forward pass wrote them), input gradients out (every row
// written, zeros for surfels that are not visible).
int mr_plan_backward(void* handle, const float* g_features, const float* g_alpha,
                     const float* g_normal, const float* g_depth, const float* g_median,
                     const float* g_distortion, float* means, float* quats, float* scales,
                     float* opacities, float* features, float* background, float* means2d) {
  try {
    const OutputGrads go{g_features, g_alpha, g_normal, g_depth, g_median, g_distortion};
    const InputGrads gi{means, quats, scales, opacities, features, background, means2d};
    composite_backward(*static_cast<Plan*>(handle), go, gi);
    return 0;
  } catch (...) {
    return 1;
  }
}

}  // extern "C"
