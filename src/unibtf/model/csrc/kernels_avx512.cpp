/* The AVX-512 variant of the kernels: 16-float zmm vectors; the register tile is
 * 6 rows x 4 vectors, 24 accumulators of the 32 zmm registers. Only called where the
 * CPU reports avx512f (ops.cpp). */
#if defined(__x86_64__) || defined(_M_X64)
#include <cstdlib>

#include "kernels.h"

/* after every standard header: only this variant's own code gets the target */
#pragma GCC push_options
#pragma GCC target("avx512f,avx2,fma")
#define UNIBTF_TARGETED
#define UNIBTF_VW 16
#define UNIBTF_NVMAX 4
#define UNIBTF_MR 6
#define UNIBTF_ISA "avx512"
#define UNIBTF_GETTER kernels_avx512
#include "kernels_impl.h"
#endif
