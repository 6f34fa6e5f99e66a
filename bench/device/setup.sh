#!/usr/bin/env bash
# Unpack the carried dependency parts (/tmp/dd/site-*) into /tmp/site_gpu and the GL loaders.
set -euo pipefail
if [ ! -d /tmp/site_gpu/warp ]; then
  cat /tmp/dd/site-* | xz -d -T8 | tar -C /tmp -xf -
fi
# wheels carried beside the parts (.whl/, e.g. a package a part lacks) go into the same site
if ls .whl/*.whl >/dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site_gpu .whl/*.whl
fi
# GL loaders carried in .gl/ (only where a run needs OpenGL/EGL; absent otherwise)
if ls .gl/*.deb >/dev/null 2>&1; then
  for f in .gl/*.deb; do dpkg -x "$f" /; done
  ldconfig
fi
source bench/device/env.sh
python -c "import warp, mujoco, mujoco_warp, metaworld, torchrl, tensordict, hydra; print('deps ok', warp.__version__, mujoco.__version__)"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
