// The wide kernels for the sse path (flags in server/CMakeLists.txt).
#define SRDH_SIMD_NS simd_sse
#include "core/simd/wide_kernels_impl.h"
