// The argument structs of the C ABI (raster_api.cpp), mirrored field for field by the ctypes
// structures of abi.py.
//
// Every call takes one struct whose first field is struct_size, the caller's sizeof of it: the
// library refuses a struct of another size (MR_STRUCT_SIZE), so a Python side and a compiled
// library that disagree on the layout fail with a clear error instead of reading past the end.
// The pointers are checked on the Python side (dtype, device, contiguity, exact shape) before
// they are written here; sizes below name those shapes (M surfels, D channels, W x H pixels).
#pragma once

#include <cstdint>

extern "C" {

enum MrStatus : int {
  MR_OK = 0,
  MR_NO_MEMORY = 1,      // an allocation failed
  MR_STRUCT_SIZE = 2,    // struct_size is not this library's sizeof of the struct
  MR_BAD_ARGUMENT = 3,   // an id, a buffer size or a surfel count (2^31 or more) it does not take
};

// mr_plan_create: the inputs of one rasterisation (float32 unless noted, row-major).
struct MrPlanInputs {
  int64_t struct_size;
  int64_t M, D, width, height;
  double near_plane, far_plane;
  int64_t nthreads;
  const double* K;          // 3 x 3, float64
  const float* means;       // M x 3
  const float* quats;       // M x 4
  const float* scales;      // M x 2
  const float* opacities;   // M
  const float* features;    // M x D
  const float* background;  // D
};

// mr_plan_forward: the images it writes (H x W x channels).
struct MrForwardOutputs {
  int64_t struct_size;
  float* features;    // H x W x D
  float* alpha;       // H x W x 1
  float* normal;      // H x W x 3
  float* depth;       // H x W x 1
  float* median;      // H x W x 1
  float* distortion;  // H x W x 1
};

// mr_plan_backward: the gradients of the forward's images in (g_*, shaped as MrForwardOutputs),
// the gradients of the plan's inputs out (d_*, every row written, zeros for invisible surfels).
struct MrBackwardGrads {
  int64_t struct_size;
  const float* g_features;
  const float* g_alpha;
  const float* g_normal;
  const float* g_depth;
  const float* g_median;
  const float* g_distortion;
  float* d_means;       // M x 3
  float* d_quats;       // M x 4
  float* d_scales;      // M x 2
  float* d_opacities;   // M
  float* d_features;    // M x D
  float* d_background;  // D
  float* d_means2d;     // M x 2
};

}  // extern "C"
