// The wide kernels for the avx2 path (flags in server/CMakeLists.txt).
#define SRDH_SIMD_NS simd_avx2
#include "core/simd/wide_kernels_impl.h"
