// The wide kernels for the avx512 path (flags in server/CMakeLists.txt).
#define SRDH_SIMD_NS simd_avx512
#include "core/simd/wide_kernels_impl.h"
