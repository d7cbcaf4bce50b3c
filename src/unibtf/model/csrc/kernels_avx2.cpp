/* The AVX2 + FMA variant of the kernels: 8-float ymm vectors; the register tile is
 * 6 rows x 2 vectors, 12 accumulators of the 16 ymm registers. Only called where the
 * CPU reports avx2 and fma (ops.cpp). */
#if defined(__x86_64__) || defined(_M_X64)
#include <cstdlib>

#include "kernels.h"

/* after every standard header: only this variant's own code gets the target */
#pragma GCC push_options
#pragma GCC target("avx2,fma")
#define UNIBTF_TARGETED
#define UNIBTF_VW 8
#define UNIBTF_NVMAX 2
#define UNIBTF_MR 6
#define UNIBTF_ISA "avx2"
#define UNIBTF_GETTER kernels_avx2
#include "kernels_impl.h"
#endif
