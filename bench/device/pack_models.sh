#!/usr/bin/env bash
# Here (CPU machine, registry access): the stack the model-only GPU checks import (torchrl, tensordict,
# mujoco, metaworld, gymnasium, hydra; no Warp), for the GPU host's Python 3.12, as ONE archive that
# travels in one call beside the working tree: .devdeps/models.tar.xz (~45 MB) + .devdeps/models_x/
# (cffi + pycparser, which mujoco's glfw import needs and the host lacks). ~6 min on 2 cores.
#   then, one call: carry [".devdeps/models.tar.xz", ".devdeps/models_x"], command:
#     bash bench/device/models_check.sh        (bench/device/stacked_check.py + bench/stacked_encoders.py)
set -euo pipefail
OUT=.devdeps; W=/tmp/pack_models
grep -qxF "/$OUT/" .git/info/exclude 2>/dev/null || echo "/$OUT/" >> .git/info/exclude
rm -rf "$W" && mkdir -p "$W/whl" "$W/site" "$OUT/models_x"
plat="--python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64
      --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform manylinux_2_34_x86_64"
python3 -m pip download -q --no-deps --only-binary=:all: $plat -d "$W/whl" mujoco==3.17.0 metaworld==3.0.0 \
  gymnasium==1.4.0 farama-notifications torchrl==0.15.0 tensordict==0.15.7 pyvers glfw hydra-core==1.3.8 \
  omegaconf==2.3.1 hoptorch 2> >(grep -v WARNING >&2)
python3 -m pip wheel -q --no-deps -w "$W/whl" antlr4-python3-runtime==4.9.3   # published as source only
for w in "$W"/whl/*.whl; do unzip -q -o "$w" -d "$W/site"; done   # a wheel is a zip of its install
rm -rf "$W/site/mujoco/experimental" "$W/site/bin"                 # MuJoCo Studio: imported by nothing here
tar -C "$W/site" -cf - . | xz -9 -T2 > "$OUT/models.tar.xz"
python3 -m pip download -q --no-deps --only-binary=:all: $plat -d "$W/x" cffi pycparser 2> >(grep -v WARNING >&2)
for w in "$W"/x/*.whl; do unzip -q -o "$w" -d "$OUT/models_x"; done
ls -la "$OUT/models.tar.xz"; du -sh "$OUT/models_x"
