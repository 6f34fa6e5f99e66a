"""GPU host: the mobilenet_v2 teacher against torchvision's own MobileNetV2 (the host has torchvision;
the CPU install cannot), on the CPU and on CUDA, and one CLAR pre-training step with it on CUDA.

    python3 -m pip install -q --no-index --no-deps --target /tmp/site_mnv2 .whl/*.whl   # tensordict, pyvers, the weights
    PYTHONPATH=/tmp/site_mnv2:src python3 bench/device/mobilenet_teacher_check.py $OUT

Prints, and saves to ``$OUT/torchvision_reference.json``, torchvision's logits (top-5, norm) on the
two inputs that ``tests/test_teacher_mobilenet.py`` pins, and the largest differences between our
network and torchvision's (logits, and the stride-16 map on the teacher's padded input).
"""

from __future__ import annotations

import json
import sys
import time

import torch

sys.path.insert(0, "tests")
from test_teacher_mobilenet import analytic_image, grace_hopper_224  # noqa: E402

from clar_rl.models import build_pretrainer  # noqa: E402
from clar_rl.models.teachers import MobileNetV2ImageTeacher, mobilenet_v2_weights_path  # noqa: E402


def main(out: str) -> None:
    import torchvision
    from torchvision.models import mobilenet_v2

    print("torch", torch.__version__, "torchvision", torchvision.__version__, torch.cuda.get_device_name(0))
    path = mobilenet_v2_weights_path()
    ref = mobilenet_v2()
    ref.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    ref.eval()
    ours = MobileNetV2ImageTeacher()
    inputs = {"analytic": analytic_image(), "grace_hopper": grace_hopper_224()}
    record: dict = {"torch": torch.__version__, "torchvision": torchvision.__version__, "device": torch.cuda.get_device_name(0)}
    for dev in ("cpu", "cuda"):
        ref.to(dev)
        ours.to(dev)
        for name, x in inputs.items():
            xn = ((x - ours.mean.cpu()) / ours.std.cpu()).to(dev)
            with torch.no_grad():
                lr, lo = ref(xn), ours.net(xn)
                net_in = ours.network_input(x.to(dev))
                fr = ref.features[:14](net_in)[..., 1:, 1:]
                _, fo = ours.features_of(net_in)
            top = lr[0].topk(5)
            row = {"top5": top.indices.tolist(), "top5_logits": [round(v, 5) for v in top.values.tolist()],
                   "norm": round(float(lr.norm()), 5), "max_abs_logit_diff": float((lr - lo).abs().max()),
                   "max_abs_map_diff": float((fr - fo).abs().max())}
            record[f"{name}_{dev}"] = row
            print(name, dev, row)
    # the teacher on CUDA vs the CPU, uint8 input of a render size
    img = torch.randint(0, 256, (8, 96, 128, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    cpu = MobileNetV2ImageTeacher().encode(img)
    gpu = MobileNetV2ImageTeacher(device="cuda").encode(img.cuda())
    record["encode_cuda_vs_cpu"] = {
        "shapes": [list(gpu.global_feature.shape), list(gpu.feature_map.shape)], "uv_scale": gpu.uv_scale.tolist(),
        "device": str(gpu.feature_map.device), "global_max_abs": float((gpu.global_feature.cpu() - cpu.global_feature).abs().max()),
        "map_max_abs": float((gpu.feature_map.cpu() - cpu.feature_map).abs().max()),
    }
    print("encode cuda vs cpu", record["encode_cuda_vs_cpu"])
    # one pre-training step with the teacher live on CUDA under bf16 autocast
    from tensordict import TensorDict

    from clar_rl.ops import fovy_intrinsics

    n, V, hw = 64, 2, 128
    g = torch.Generator().manual_seed(0)
    extr = torch.eye(4).expand(n, V, 4, 4).clone()
    extr[..., :3, 3] = torch.tensor([0.2, 0.8, 1.5])
    batch = TensorDict({
        "point_cloud": torch.rand(n, 1024, 3, generator=g) * 0.4 + torch.tensor([0.0, 0.6, 0.0]),
        "views": TensorDict({"rgb": torch.randint(0, 255, (n, V, hw, hw, 3), dtype=torch.uint8, generator=g),
                             "depth": torch.full((n, V, hw, hw), 1.5), "intrinsics": fovy_intrinsics(45.0, hw, hw).expand(n, V, 3, 3).clone(),
                             "extrinsics": extr}, batch_size=[n, V]),
    }, batch_size=[n]).to("cuda")
    model = build_pretrainer({"encoder": {"preset": "small"}, "image_teacher": {"kind": "mobilenet_v2"}, "text_teacher": "none"}).cuda()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    for step in range(3):
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        with torch.autocast("cuda", dtype=torch.bfloat16):
            losses = model(batch)
        losses["loss"].backward()
        opt.step()
        opt.zero_grad()
        torch.cuda.synchronize()
        print("step", step, {k: round(float(losses[k]), 4) for k in ("loss", "loss_mae", "loss_pi", "loss_local", "local_valid_fraction")},
              f"{time.perf_counter() - t0:.3f} s")
    record["pretrain_step_cuda"] = {k: float(losses[k]) for k in ("loss", "loss_pi", "loss_local")}
    teacher = model.frozen_image_teacher
    record["teacher_after_training"] = {"training": teacher.training, "requires_grad": any(p.requires_grad for p in teacher.parameters()),
                                        "in_state_dict": any("features.13." in k for k in model.state_dict())}
    print(record["teacher_after_training"])
    with open(f"{out}/torchvision_reference.json", "w") as f:
        json.dump(record, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
