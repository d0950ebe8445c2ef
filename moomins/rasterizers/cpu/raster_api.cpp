// The C ABI of the library (called through ctypes from function.py; structs in raster_abi.h,
// mirrored in abi.py).
//
// A call sequence: mr_plan_create (projection, order, binning) -> mr_plan_get (visible, means2d
// values, ...) -> mr_plan_forward -> mr_plan_backward (any number of times) -> mr_plan_free.
// No C++ exception crosses the ABI: failures return a non-zero MrStatus.
#include "raster_abi.h"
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

// On MR_OK, *handle is the new plan (free it with mr_plan_free); otherwise it is left null.
int mr_plan_create(const MrPlanInputs* in, void** handle) {
  *handle = nullptr;
  if (in->struct_size != (int64_t)sizeof(MrPlanInputs)) return MR_STRUCT_SIZE;
  const int64_t M = in->M;
  // Surfel indices, record slots and entry numbers are held in 32 bits (raster_plan.h).
  if (M < 0 || M >= ((int64_t)1 << 31)) return MR_BAD_ARGUMENT;
  const int D = (int)in->D;
  Plan* plan = nullptr;
  try {
    plan = acquire_plan();
    plan->f = make_frame((int)in->width, (int)in->height, D, in->near_plane, in->far_plane);
    plan->M = M;
    plan->n = 0;
    plan->n_pairs = 0;
    plan->nthreads = in->nthreads > 0 ? (int)in->nthreads : 1;
    for (int c = 0; c < 9; ++c) plan->K[c] = in->K[c];
    plan->means.assign(in->means, in->means + 3 * M);
    plan->quats.assign(in->quats, in->quats + 4 * M);
    plan->scales.assign(in->scales, in->scales + 2 * M);
    plan->background.assign(in->background, in->background + D);
    StageTimer timer;
    timer.lap("copy inputs");
    project_all(*plan, in->opacities);
    timer.lap("project");
    sort_visible(*plan);
    timer.lap("sort");
    pack_and_bin(*plan, in->opacities, in->features);
    timer.lap("pack + bin");
    *handle = plan;
    return MR_OK;
  } catch (...) {
    delete plan;
    return MR_NO_MEMORY;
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

// Copies one array of the plan into out, which holds out_bytes: 0 visible (M uint8), 1 means2d
// values (M x 2 float), 2 centres (M x 2), 3 ray transforms (M x 9), 4 normals (M x 3), 5 rho_cut
// (M), 6 footprint boxes (M x 4 int32), 7 compositing order (n int64). Returns MR_OK, or
// MR_BAD_ARGUMENT for an unknown id or an out_bytes that is not the array's size.
int mr_plan_get(void* handle, int what, void* out, int64_t out_bytes) {
  const Plan& plan = *static_cast<Plan*>(handle);
  auto copy = [out, out_bytes](const auto& v) {
    const int64_t bytes = (int64_t)(v.size() * sizeof(v[0]));
    if (bytes != out_bytes) return (int)MR_BAD_ARGUMENT;
    std::memcpy(out, v.data(), bytes);
    return (int)MR_OK;
  };
  switch (what) {
    case 0: return copy(plan.visible);
    case 1: return copy(plan.ndc);
    case 2: return copy(plan.centers);
    case 3: return copy(plan.rt);
    case 4: return copy(plan.normals);
    case 5: return copy(plan.rho_cut);
    case 6: return copy(plan.bboxes);
    case 7: return copy(plan.sel);
    default: return MR_BAD_ARGUMENT;
  }
}

int mr_plan_forward(void* handle, const MrForwardOutputs* out) {
  if (out->struct_size != (int64_t)sizeof(MrForwardOutputs)) return MR_STRUCT_SIZE;
  try {
    StageTimer timer;
    composite_forward(*static_cast<Plan*>(handle), out->features, out->alpha, out->normal,
                      out->depth, out->median, out->distortion);
    timer.lap("forward");
    return MR_OK;
  } catch (...) {
    return MR_NO_MEMORY;
  }
}

int mr_plan_backward(void* handle, const MrBackwardGrads* g) {
  if (g->struct_size != (int64_t)sizeof(MrBackwardGrads)) return MR_STRUCT_SIZE;
  try {
    const OutputGrads go{g->g_features, g->g_alpha, g->g_normal, g->g_depth, g->g_median,
                         g->g_distortion};
    const InputGrads gi{g->d_means, g->d_quats, g->d_scales, g->d_opacities, g->d_features,
                        g->d_background, g->d_means2d};
    composite_backward(*static_cast<Plan*>(handle), go, gi);
    return MR_OK;
  } catch (...) {
    return MR_NO_MEMORY;
  }
}

}  // extern "C"
