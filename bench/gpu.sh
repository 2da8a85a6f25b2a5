#!/usr/bin/env bash
# Builds and runs the whole GPU benchmark of the retrieval engine (issue 3) in one go, on a
# machine with a GPU (written for NVIDIA; any Vulkan, Metal or DX12 adapter works), and prints
# one Markdown table: median latency per query of every case of the CPU benchmark on the wgpu
# backend, its achieved GB/s against the card's copy bandwidth measured in the same run, and
# the CPU backend's figure beside it. Meant to finish in under 8 minutes on an H100 host.
#
#   bench/gpu.sh                      build (cargo bench profile) and run the full table
#   bench/gpu.sh --no-cpu             GPU only
#   bench/gpu.sh --entries 50000      other cases (flags of bench/benches/gpu_table.rs)
#   GPU_TABLE_BIN=path bench/gpu.sh   run a prebuilt gpu_table binary (machines without
#                                     crates.io: build it elsewhere with
#                                     `cargo bench -p bench --bench gpu_table --no-run`)
#
# The table is also written to $OUT/gpu-bench.md when OUT is set, else bench/gpu-bench.md.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
start=$(date +%s)

echo "== machine"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.memory --format=csv || echo "(no nvidia-smi)"
nproc
grep -m1 "model name" /proc/cpuinfo || true

# Vulkan loader and, in headless NVIDIA containers, the driver's ICD file (the driver ships
# libGLX_nvidia/libEGL_nvidia but the container image may lack the JSON that names it).
if ! ldconfig -p | grep -q 'libvulkan.so.1'; then
  if [ -f "$root/bench/vulkan/libvulkan.so.1" ]; then
    export LD_LIBRARY_PATH="$root/bench/vulkan${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  else
    echo "warning: no Vulkan loader (libvulkan.so.1); install libvulkan1 or put it in bench/vulkan/" >&2
  fi
fi
if command -v nvidia-smi >/dev/null; then
  have_icd=0
  for d in /etc/vulkan/icd.d /usr/share/vulkan/icd.d /usr/local/share/vulkan/icd.d; do
    ls "$d"/nvidia*.json >/dev/null 2>&1 && have_icd=1
  done
  if [ "$have_icd" = 0 ]; then
    lib=$(ldconfig -p | awk '/libGLX_nvidia.so.0|libEGL_nvidia.so.0/ {print $NF; exit}')
    if [ -n "$lib" ]; then
      icd=$(mktemp --suffix=.json)
      printf '{"file_format_version":"1.0.0","ICD":{"library_path":"%s","api_version":"1.3"}}\n' "$lib" > "$icd"
      export VK_DRIVER_FILES="$icd" VK_ICD_FILENAMES="$icd"
      echo "using a generated NVIDIA Vulkan ICD file for $lib"
    else
      echo "warning: no NVIDIA Vulkan ICD and no libGLX_nvidia/libEGL_nvidia found" >&2
    fi
  fi
fi
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"

bin="${GPU_TABLE_BIN:-}"
if [ -z "$bin" ]; then
  echo "== build"
  export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$root/target}"
  bin=$(cargo bench -p bench --bench gpu_table --no-run --message-format=json 2>/dev/null \
    | grep '"executable":"' | grep gpu_table | sed 's/.*"executable":"\([^"]*\)".*/\1/' | tail -n 1)
  [ -x "$bin" ] || { cargo bench -p bench --bench gpu_table --no-run; exit 1; }
fi
echo "built/started in $(( $(date +%s) - start )) s"

echo "== run"
out="${OUT:-$root/bench}/gpu-bench.md"
timeout 420 "$bin" "$@" | tee "$out"
echo "table written to $out; total $(( $(date +%s) - start )) s"
