# Sourced by scripts/test.sh (and handy in a shell): points the build and the tests at the
# Python venv made by scripts/setup-test-env.sh.
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
export AUTOINTERVENE_PYTHON="$root/.venv/bin/python"
export PATH="$root/.venv/bin:$PATH"
# policy_adapters: ONNX Runtime from the onnxruntime wheel (ort, load-dynamic) and libtorch from
# the torch wheel (tch, LIBTORCH_USE_PYTORCH); libtorch_cpu needs the wheel's CUDA runtime libs
# on the loader path even on a machine without a GPU.
_pa_site=$(ls -d "$root"/.venv/lib/python3*/site-packages 2>/dev/null | head -n 1)
if [ -n "$_pa_site" ]; then
  _pa_ort=$(ls "$_pa_site"/onnxruntime/capi/libonnxruntime.so.* 2>/dev/null | head -n 1)
  [ -n "$_pa_ort" ] && export ORT_DYLIB_PATH="$_pa_ort"
  export LIBTORCH_USE_PYTORCH=1
  _pa_ld="$_pa_site/torch/lib"
  for _pa_d in "$_pa_site"/nvidia/*/lib "$_pa_site"/nvidia/*/*/lib; do
    [ -d "$_pa_d" ] && _pa_ld="$_pa_ld:$_pa_d"
  done
  export LD_LIBRARY_PATH="$_pa_ld${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  unset _pa_ort _pa_ld _pa_d
fi
unset _pa_site
# engine GPU backend: its tests run on whatever wgpu adapter exists (lavapipe from
# mesa-vulkan-drivers in CI) and fail, rather than skip, when there is none. Mesa's Vulkan
# loader warns on every device open without a runtime dir.
export AUTOINTERVENE_REQUIRE_GPU=1
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"
# runtime: the LeRobot 0.4.4 overlay (scripts/setup-test-env.sh) for the LeRobot export test.
export AUTOINTERVENE_LEROBOT04="$root/.lerobot04"
