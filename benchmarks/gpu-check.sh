#!/usr/bin/env bash
# On a CUDA machine, from the repository root: the CUDA tests and the GPU benchmarks, in steps
# that each fit one call of the device tool:
#   bash benchmarks/gpu-check.sh tests recon        # CUDA tests; the dissertation's 512^3 problem
#   bash benchmarks/gpu-check.sh ladder phantoms    # the 512^3 problem again + the 128^3..2048^3 ladder; phantoms
#   bash benchmarks/gpu-check.sh scale              # out-of-core 2048^3 FDK under a 16 GB budget
#   bash benchmarks/gpu-check.sh probe              # which tile-FFT lengths / block sizes compile
#   bash benchmarks/gpu-check.sh texture            # the texture unit's 3-D / 2-D filtering rates
#   bash benchmarks/gpu-check.sh study              # the sensitivity study at the dissertation's sizes
#   bash benchmarks/gpu-check.sh astra              # ASTRA's FP3D/BP3D/FDK_CUDA beside ours (benchmarks/NOTES-astra.md)
#   bash benchmarks/gpu-check.sh cluster            # study throughput: serial, local:1, local:2 (Dask)
# (no arguments: all of them).  Logs and JSON go to ${OUT:-.}; regenerate benchmarks/RESULTS.md with
#   python -m benchmarks.results_md   (after adding the new JSON under benchmarks/runs/ to benchmarks/RESULTS-runs.txt)
# STEP_TIMEOUT (seconds, default 580) bounds each step, so one failure does not eat the call.
# The CUDA tests compare with the CPU, so the GPU host's Warp needs its CPU back end too: the
# staged Warp (../shared/device/prepare-warp) leaves out warp-clang.so (70 MB, 20 MB as xz), so
# stage it beside part 1 and unpack it after install.sh:
#   here:      mkdir -p .device/warp-clang && xz -c "$(python3 -c 'import warp, os; print(os.path.dirname(warp.__file__))')/bin/warp-clang.so" > .device/warp-clang/warp-clang.so.xz
#   call 1:    carry .device/warp1 and .device/warp-clang; cp both into $HOME/warp-stage/
#   call 2:    bash .device/warp2/install.sh && xz -d -c $HOME/warp-stage/warp-clang.so.xz > /tmp/site/warp/bin/warp-clang.so
# CBCT_BENCH_KERNELS / CBCT_BENCH_PARTS (benchmarks/bench_reconstruction.py) shorten the recon step.
# The cluster step needs Dask, which the GPU image lacks: stage its wheels here with
#   python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#     --platform manylinux_2_28_x86_64 --platform manylinux1_x86_64 -d .device/dask dask==2026.11.0 \
#     distributed==2026.11.0 partd==1.4.2 locket==1.0.0 tblib==3.2.2 tornado==6.6.2 zict==3.0.0 \
#     cloudpickle==3.1.3 toolz==1.2.0
# (3 MB), carry .device/dask and first run: pip install --no-index --no-deps --target /tmp/site
# .device/dask/*.whl; export PYTHONPATH=/tmp/site:$PYTHONPATH (exported: the workers inherit it).
set -u
out=${OUT:-.}
limit=${STEP_TIMEOUT:-580}
export PYTHONUNBUFFERED=1
steps=${*:-tests recon ladder phantoms scale}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
for step in $steps; do
    echo "== $step ($(date +%T))"
    case $step in
        tests) timeout "$limit" python3 -m pytest -q -rs -p no:cacheprovider tests -k cuda 2>&1 \
                   | tee "$out/pytest-cuda.log" | tail -25 ;;
        recon) CBCT_BENCH_LADDER=none timeout "$limit" python3 -m benchmarks --only reconstruction --device cuda \
                   --json "$out/gpu-reconstruction.json" 2>&1 | tee "$out/bench-reconstruction.log" | tail -30 ;;
        ladder) timeout "$limit" python3 -m benchmarks --only reconstruction --device cuda \
                   --json "$out/gpu-reconstruction-ladder.json" 2>&1 | tee "$out/bench-ladder.log" | tail -30 ;;
        study) timeout "$limit" python3 -m cbct.cli study --full --seeds 1 --device cuda --quiet --out "$out/study-full" \
                   2>&1 | tee "$out/study-full.log" | tail -20 ;;
        texture) timeout "$limit" python3 -m benchmarks.probe_texture_rate --json "$out/gpu-probe-texture.json" 2>&1 \
                   | tee "$out/probe-texture.log" | tail -10 ;;
        probe) timeout "$limit" python3 -m benchmarks.probe_tile_fft --json "$out/gpu-probe-tile-fft.json" 2>&1 \
                   | tee "$out/probe-tile-fft.log" | tail -40 ;;
        cluster) timeout "$limit" python3 -m benchmarks --only cluster --device cuda --json "$out/gpu-cluster.json" \
                   2>&1 | tee "$out/bench-cluster.log" | tail -30 ;;
        astra) timeout "$limit" python3 -m benchmarks --only astra --device cuda --json "$out/gpu-astra.json" 2>&1 \
                   | tee "$out/bench-astra.log" | tail -60 ;;
        phantoms|scale) timeout "$limit" python3 -m benchmarks --only "$step" --device cuda \
                   --json "$out/gpu-$step.json" 2>&1 | tee "$out/bench-$step.log" | tail -20 ;;
        *) echo "unknown step $step (expected tests, recon, ladder, phantoms, scale, probe, texture, study, astra, cluster)"; exit 2 ;;
    esac
done
