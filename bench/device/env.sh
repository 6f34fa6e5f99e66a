# Sourced by the GPU-host scripts: the carried site-packages, EGL for MuJoCo's OpenGL baseline.
export PYTHONPATH=/tmp/site_gpu:$PWD/src${PYTHONPATH:+:$PYTHONPATH}
export PYTHONUNBUFFERED=1 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl NCCL_NVLS_ENABLE=0
if [ -f /usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json ]; then
  export __EGL_VENDOR_LIBRARY_FILENAMES=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
fi
# Warp's kernel cache: one an earlier machine sent back (.wc/warpcache.tar.gz.*, carried) saves the
# ~3 min compile; save_warp_cache [MAX_PARTS] sends this machine's back in 15 MB parts under $OUT
# (only if it fits MAX_PARTS, default 6: the 8 files a call returns).
export WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/warpcache}
# Every carried .wc* folder (.wc: the tables' render path, .wc_stream: the pre-training stream; see
# bench/device/warp_aot.py) is one archive; they merge into one cache, once per machine.
for wc in .wc*/; do
  [ -f "$WARP_CACHE_PATH/.restored_${wc%/}" ] && continue
  ls "$wc"warpcache.tar.gz.* >/dev/null 2>&1 || continue
  mkdir -p "$WARP_CACHE_PATH" && cat "$wc"warpcache.tar.gz.* | tar -C "$(dirname "$WARP_CACHE_PATH")" -xzf - \
    && touch "$WARP_CACHE_PATH/.restored_${wc%/}" && echo "warp cache restored from $wc"
done
save_warp_cache() {
  [ -d "$WARP_CACHE_PATH" ] || return 0
  (cd "$(dirname "$WARP_CACHE_PATH")" && tar czf - "$(basename "$WARP_CACHE_PATH")") | split -b 15M - /tmp/warpcache.tar.gz.
  local n; n=$(ls /tmp/warpcache.tar.gz.* | wc -l)
  echo "warp cache: $(du -sh "$WARP_CACHE_PATH" | cut -f1), $n parts of 15 MB"
  [ "$n" -le "${1:-6}" ] && mv /tmp/warpcache.tar.gz.* "$OUT"/
  rm -f /tmp/warpcache.tar.gz.*
}
