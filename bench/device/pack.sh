#!/usr/bin/env bash
# Here (CPU machine, registry access): build the site-packages the GPU host lacks, for its
# Python 3.12, as xz-compressed tar parts of at most PART_MB each under .devdeps/
# (git-ignored). bench/device/setup.sh unpacks them there into /tmp/site_gpu.
#
# usage: bash bench/device/pack.sh            then carry .devdeps/site-NN one per call:
#   call k: mkdir -p /tmp/dd && cp .devdeps/site-NN /tmp/dd/   (carry [".devdeps/site-NN"])
set -euo pipefail
# LEAN=1 (CUDA-only work): leave out Warp's CPU JIT (warp-clang, 19 MB compressed) and its tests and
# examples, so the stack fits three calls of 44 MiB parts; the GPU host then has no Warp CPU device
# (bench/device/sites_check.py takes a CPU reference made here instead).
LEAN=${LEAN:-0}
PART_MB=${PART_MB:-$([ "$LEAN" = 1 ] && echo 44 || echo 39)}  # + the ~18 MiB working tree stays under the 64 MiB a call carries
OUT=.devdeps
grep -qxF "/$OUT/" .git/info/exclude 2>/dev/null || echo "/$OUT/" >> .git/info/exclude
rm -rf "$OUT" /tmp/pack_site && mkdir -p "$OUT" /tmp/pack_site/site_gpu /tmp/pack_site/whl
# antlr4 4.9.3 (what hydra 1.3 needs) is published as source only: build its pure-Python wheel here
python3 -m pip wheel -q --no-deps -w /tmp/pack_site/whl antlr4-python3-runtime==4.9.3
python3 -m pip install -q --no-deps --disable-pip-version-check --only-binary=:all: --no-compile --find-links /tmp/pack_site/whl \
  --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform manylinux_2_34_x86_64 \
  --platform manylinux_2_31_x86_64 --target /tmp/pack_site/site_gpu \
  mujoco==3.17.0 mujoco-warp==3.17.0 warp-lang==1.19.0 metaworld==3.0.0 gymnasium==1.4.0 \
  farama-notifications torchrl==0.15.0 tensordict==0.15.7 hoptorch pyvers glfw pyopengl \
  hydra-core==1.3.8 omegaconf==2.3.1 antlr4-python3-runtime==4.9.3 2> >(grep -v "WARNING" >&2)
# the GPU host has its own numpy/torch/etc.: never shadow them
rm -rf /tmp/pack_site/site_gpu/{numpy,numpy-*,torch,torch-*,bin} 2>/dev/null || true
# imported by nothing here: MuJoCo Studio/ImGui (41 MB), torchrl example scripts
rm -rf /tmp/pack_site/site_gpu/mujoco/experimental /tmp/pack_site/site_gpu/sota-implementations
if [ "$LEAN" = 1 ]; then
  rm -rf /tmp/pack_site/site_gpu/warp/bin/warp-clang.so /tmp/pack_site/site_gpu/warp/tests /tmp/pack_site/site_gpu/warp/examples
fi
(cd /tmp/pack_site && tar cf - site_gpu | xz -T2 -6 | split -b "${PART_MB}m" -d - "$OLDPWD/$OUT/site-")
ls -la "$OUT"
