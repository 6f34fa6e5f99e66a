#!/usr/bin/env bash
# GPU host: pre-training benchmark, multi-view data set build, then a real CLAR pre-training run
# sized to the time left; what comes back lies under $OUT (at most 8 files).
set -uo pipefail
source bench/device/env.sh
BUDGET_S=${BUDGET_S:-120}           # seconds of pre-training (SIGTERM then: the trainer checkpoints and exits)
T0=$(date +%s)
timeout 60 python bench/pretrain.py --device cuda --preset base --batch 256 --steps 5 --warmup 2 --no-compile --out "$OUT" 2>&1 | grep -v "^Module " | tail -8
timeout 100 python recipes/build_pretrain_data.py out_dir=/tmp/data episodes_per_task=2 steps_per_episode=60 frame_stride=2 \
  image_size=128 shard_size=512 num_envs=16 num_threads=null device=cuda progress=false 2>&1 | tail -12
STEPS=${STEPS:-2000}
timeout -s TERM $BUDGET_S python recipes/pretrain.py data.path=/tmp/data model=small teacher.text=precomputed \
  teacher.text_checkpoint=$PWD/assets/minilm_task_descriptions.pt optim.batch_size=256 optim.total_steps=$STEPS \
  optim.warmup_steps=$((STEPS / 20)) checkpoint.every_n_steps=$((STEPS / 4)) run_dir=/tmp/run progress=false 2>&1 | tail -25
python - <<'PY'
# export: the encoder weights (what downstream recipes load) + curves + summary, under 8 files
import json, os, shutil, tarfile
from pathlib import Path
out = Path(os.environ["OUT"]); run = Path("/tmp/run")
for f in ["losses.csv", "loss_curves.png", "summary.json"]:
    if (run / f).exists():
        shutil.copy(run / f, out / f)
from clar_rl.storage.checkpoint import latest_checkpoint
ck = latest_checkpoint(run)
print("latest checkpoint", ck)
with tarfile.open(out / "checkpoint.tar", "w") as tar:
    for f in sorted(Path(ck).iterdir()):
        if not f.name.startswith("optimizer"):
            tar.add(f, arcname=f"{ck.name}/{f.name}")
size = (out / "checkpoint.tar").stat().st_size
print("checkpoint.tar", size)
if size > 15_000_000:  # files come back only up to 16 MB each: split
    data = (out / "checkpoint.tar").read_bytes()
    for i in range(0, len(data), 15_000_000):
        (out / f"checkpoint.tar.{i // 15_000_000:02d}").write_bytes(data[i : i + 15_000_000])
    (out / "checkpoint.tar").unlink()
PY
du -sh /tmp/data; ls -la "$OUT"; echo "elapsed $(( $(date +%s) - T0 )) s"
