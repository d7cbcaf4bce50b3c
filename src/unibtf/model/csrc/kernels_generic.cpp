/* The generic variant of the kernels: the compiler's baseline instruction set (SSE2 on
 * x86-64, NEON on aarch64), 4-float vectors, no FMA. Runs on every CPU. */
#include <cstdlib>

#include "kernels.h"

#define UNIBTF_VW 4
#define UNIBTF_NVMAX 2
#define UNIBTF_MR 6
#define UNIBTF_ISA "generic"
#define UNIBTF_GETTER kernels_generic
#include "kernels_impl.h"
