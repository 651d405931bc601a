/* libcufft.so.11 that forwards to the host's cuFFT (CUDA 13's libcufft.so.12).
 *
 * Why: astra-toolbox 2.5's wheel links libcufft.so.11 (CUDA 12's cuFFT 11, a 200 MB wheel) and
 * takes five functions from it, with the symbol version `libcufft.so.11`.  The GPU host has
 * CUDA 13's cuFFT, whose C API for these five calls is the same (cufftHandle and cufftType are
 * ints, the data pointers device pointers, the stream a driver stream handle shared by all
 * runtimes).  This library answers the loader under the old name and version and calls the
 * host's cuFFT for every call, so ASTRA's own FFT filtering (FDK_CUDA's ramp filter) runs,
 * on the host's cuFFT build.
 *
 * Target: $CUFFT_SHIM_TARGET (a path), else "libcufft.so.12" on the loader's search path.
 * Build: see build.sh beside this file.
 */
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>

typedef int cufftResult;
typedef int cufftHandle;
typedef int cufftType;
typedef void *cudaStream_t;

static void *target(const char *name)
{
    static void *lib;
    if (!lib) {
        const char *path = getenv("CUFFT_SHIM_TARGET");
        lib = dlopen(path && *path ? path : "libcufft.so.12", RTLD_NOW | RTLD_LOCAL);
        if (!lib) {
            fprintf(stderr, "cufft shim: cannot load the host's cuFFT: %s\n", dlerror());
            abort();
        }
    }
    void *fn = dlsym(lib, name);
    if (!fn) {
        fprintf(stderr, "cufft shim: %s not found in the host's cuFFT: %s\n", name, dlerror());
        abort();
    }
    return fn;
}

#define FORWARD(ret, name, params, args)                     \
    ret name params                                          \
    {                                                        \
        static ret(*fn) params;                              \
        if (!fn) fn = (ret(*) params)target(#name);          \
        return fn args;                                      \
    }

FORWARD(cufftResult, cufftPlan1d, (cufftHandle *plan, int nx, cufftType type, int batch), (plan, nx, type, batch))
FORWARD(cufftResult, cufftExecR2C, (cufftHandle plan, float *idata, void *odata), (plan, idata, odata))
FORWARD(cufftResult, cufftExecC2R, (cufftHandle plan, void *idata, float *odata), (plan, idata, odata))
FORWARD(cufftResult, cufftDestroy, (cufftHandle plan), (plan))
FORWARD(cufftResult, cufftSetStream, (cufftHandle plan, cudaStream_t stream), (plan, stream))

/* which cuFFT answered (for the benchmark's log) */
int cufft_shim_target_version(void)
{
    cufftResult (*get)(int *) = (cufftResult(*)(int *))target("cufftGetVersion");
    int v = -1;
    get(&v);
    return v;
}
