"""bench/device/warp_aot.py: CUDA kernels built on a machine without a GPU land where Warp's CUDA
loader looks for them (module id of the default CUDA block size, not the CPU's block_dim=1)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

wp = pytest.importorskip("warp")
ROOT = Path(__file__).resolve().parents[1]


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def aot():
    return _load(ROOT / "bench/device/warp_aot.py", "warp_aot_under_test")


def test_compiles_loaded_modules_under_their_cuda_identifier(aot, tmp_path):
    wp.init()
    from warp._src.context import runtime  # bound by init()

    if 90 not in getattr(runtime, "nvrtc_supported_archs", set()):
        pytest.skip("this Warp build has no NVRTC for sm_90")
    kmod = _load(ROOT / "tests/fixtures/warp_aot_kernel.py", "warp_aot_kernel_fixture")
    x = wp.zeros(4, dtype=float, device="cpu")
    wp.launch(kmod.add_one, dim=4, inputs=[x], device="cpu")  # loads the module on the CPU (block_dim 1)
    assert x.numpy().tolist() == [1.0] * 4
    module = kmod.add_one.module
    assert module in aot.loaded_modules()
    cuda_id = module.get_module_identifier(block_dim=module.options["block_dim"])
    assert cuda_id != module.get_module_identifier(block_dim=1)  # the CPU's id: it would never be found

    # only the fixture's module: the suite's other tests load dozens of mujoco-warp modules
    n, failed = aot.compile_all(tmp_path / "warpcache", arch=90, ptx=True, modules=[module])
    assert failed == [] and n == 2
    d = tmp_path / "warpcache" / cuda_id
    assert (d / f"{cuda_id}.sm90.cubin").stat().st_size > 0
    assert (d / f"{cuda_id}.sm{min(90, runtime.default_ptx_arch)}.ptx").stat().st_size > 0
    assert (d / f"{cuda_id}.meta").exists()


def test_pack_restores_as_env_sh_does(aot, tmp_path):
    cache = tmp_path / "build" / "cache"
    (cache / "wp_mod_abc").mkdir(parents=True)
    payload = os.urandom(2_300_000)
    (cache / "wp_mod_abc" / "wp_mod_abc.sm90.cubin").write_bytes(payload)
    parts = aot.pack(cache, tmp_path / "wc", part_mb=1)
    assert [p.name for p in parts] == ["warpcache.tar.gz.aa", "warpcache.tar.gz.ab", "warpcache.tar.gz.ac"]
    restore = tmp_path / "restore"
    restore.mkdir()
    # the command bench/device/env.sh runs on the GPU host
    subprocess.run(f"cat {tmp_path}/wc/warpcache.tar.gz.* | tar -C {restore} -xzf -", shell=True, check=True)
    assert (restore / "warpcache/wp_mod_abc/wp_mod_abc.sm90.cubin").read_bytes() == payload
