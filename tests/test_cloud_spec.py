"""CloudSpec (the cloud settings, checked once and passed whole) and Backend (the physics, resolved once)."""

import dataclasses
import json
import pickle

import pytest
import torch

from clar_rl.envs.backend import BACKEND_CHOICES, DEFAULT_BACKEND, Backend
from clar_rl.transforms import CloudSpec

EXPERT = "metaworld.policies.ENV_POLICY_MAP scripted expert, actions clipped to [-1, 1]"


# -- CloudSpec ---------------------------------------------------------------------------------
def test_defaults_and_the_one_normalisation():
    spec = CloudSpec()
    assert (spec.cameras, spec.height, spec.width, spec.num_points) == (("corner",), 128, 128, 1024)
    assert spec.crop is None and spec.colors is False and spec.sitegroup == (1, 1, 1, 0, 0, 0)
    assert spec.camera_poses is None and spec.channels == 3
    # a name, a list, a tuple: one tuple; sitegroup flags as ints in a tuple
    assert CloudSpec(cameras="corner2").cameras == ("corner2",)
    s = CloudSpec(cameras=["corner", "corner2"], sitegroup=[0, 0, 0, 0, 0, 0], colors=True)
    assert s.cameras == ("corner", "corner2") and s.sitegroup == (0, 0, 0, 0, 0, 0) and s.channels == 6
    assert CloudSpec(cameras=["corner"]) == CloudSpec(cameras=("corner",))


@pytest.mark.parametrize("changes, match", [
    ({"cameras": []}, r"cameras is empty: name at least one camera"),
    ({"cameras": ["corner", "corner"]}, r"lists \['corner'\] more than once"),
    ({"cameras": ["corner", 3]}, r"cameras must be camera names"),
    ({"height": 0}, r"height must be an integer >= 1; got 0"),
    ({"width": 2.5}, r"width must be an integer >= 1; got 2.5"),
    ({"num_points": True}, r"num_points must be a positive integer"),
    ({"crop": {"lo": [0, 0, 0]}}, r"crop has unknown keys \['lo'\]; valid: low, high, table_z"),
    ({"crop": {"low": [0, 0, 1], "high": [1, 1, 0]}}, r"crop: crop box needs low < high"),
    ({"crop": [0, 1]}, r"crop must be a mapping with keys low, high, table_z"),
    ({"colors": "yes"}, r"colors must be true or false, got 'yes'"),
    ({"sitegroup": [1, 1]}, r"sitegroup must be 6 flags of 0/1"),
    ({"camera_poses": {"corner2": (torch.zeros(3), torch.eye(3), 45.0)}},
     r"camera_poses moves \['corner2'\], which this chain does not render \(cameras=\['corner'\]\)"),
])
def test_every_field_is_checked_naming_it_and_the_valid_values(changes, match):
    with pytest.raises(ValueError, match=match):
        CloudSpec(**changes)
    with pytest.raises(ValueError, match=match):  # a variant is checked again
        CloudSpec().replace(**changes)


def test_cameras_are_checked_against_every_task_model():
    from clar_rl.transforms import check_cameras

    assert CloudSpec(cameras=["corner", "topview"]).check_tasks(["reach", "hammer"]).cameras == ("corner", "topview")
    with pytest.raises(ValueError, match=r"cameras=\['nocam'\]: unknown camera 'nocam'; valid cameras of this model: .*corner"):
        CloudSpec(cameras=["nocam"]).check_tasks(["reach"])
    assert check_cameras("corner", ["reach"], "eval_cameras") == ["corner"]
    with pytest.raises(ValueError, match=r"eval_cameras is empty"):
        check_cameras([], ["reach"], "eval_cameras")


def test_round_trip_through_the_manifest_json():
    xmat = torch.eye(3)
    spec = CloudSpec(cameras=["corner", "corner2"], height=40, width=48, num_points=64,
                     crop={"low": [-0.5, 0.2, 0.0], "high": [0.5, 1.0, 0.6], "table_z": 0.01}, colors=True,
                     sitegroup=[1, 0, 0, 0, 0, 0], camera_poses={"corner2": (torch.tensor([0.0, 1.0, 1.0]), xmat, 40.0)})
    d = json.loads(json.dumps(spec.to_dict()))  # what a manifest holds
    assert d == {"cameras": ["corner", "corner2"], "height": 40, "width": 48, "num_points": 64,
                 "crop": {"low": [-0.5, 0.2, 0.0], "high": [0.5, 1.0, 0.6], "table_z": 0.01}, "colors": True,
                 "sitegroup": [1, 0, 0, 0, 0, 0],
                 "camera_poses": {"corner2": [[0.0, 1.0, 1.0], xmat.tolist(), 40.0]}}
    back = CloudSpec.from_record({**d, "steps": 60, "backend": "cpu"})  # other identity fields are ignored
    assert back == spec and back.to_dict() == d
    plain = CloudSpec(cameras=["corner"], num_points=16)
    assert "camera_poses" not in plain.to_dict() and CloudSpec.from_record(plain.to_dict()) == plain


def test_a_record_lacking_a_field_is_refused_and_demo_identity_holds_every_field():
    from clar_rl.data.demos import MATCH_FIELDS, DemoConfig

    with pytest.raises(ValueError, match=r"a recorded point-cloud spec lacks sitegroup"):
        CloudSpec.from_record({"cameras": ["corner"], "height": 8, "width": 8, "num_points": 4, "crop": None,
                             "colors": False})  # what an older clar_rl recorded: no sites field
    cfg = DemoConfig(tasks=["handle-press"], steps=20, cameras="corner", height=32, width=32, num_points=16,
                     sitegroup=[0, 0, 0, 0, 0, 0], backend="cpu")
    identity = json.loads(json.dumps(cfg.identity()))  # what the set's manifest holds
    assert set(identity) == set(MATCH_FIELDS)
    spec = CloudSpec.from_record(identity)
    assert spec == CloudSpec(cameras=("corner",), height=32, width=32, num_points=16, crop=None, colors=False,
                             sitegroup=(0, 0, 0, 0, 0, 0))
    assert cfg.cameras == ["corner"] and cfg.cloud == dataclasses.replace(spec)


def test_demo_config_cloud_and_identity():
    from clar_rl.data.demos import DemoConfig

    cfg = DemoConfig(tasks=["reach"], steps=60, cameras=["corner", "corner2"], height=48, width=40, num_points=128,
                     crop={"low": [-1, 0, 0], "high": [1, 1, 1]}, colors=True, backend="auto", device="cpu")
    assert cfg.cloud == CloudSpec(cameras=("corner", "corner2"), height=48, width=40, num_points=128,
                                  crop={"low": [-1, 0, 0], "high": [1, 1, 1]}, colors=True)
    assert cfg.identity() == {
        "cameras": ["corner", "corner2"], "height": 48, "width": 40, "num_points": 128,
        "crop": {"low": [-1, 0, 0], "high": [1, 1, 1]}, "colors": True, "sitegroup": [1, 1, 1, 0, 0, 0], "camera_randomization": None,
        "steps": 60, "expert": EXPERT, "format_version": 1, "backend": "cpu",  # auto on the CPU
        "clouds": True,
    }
    backend = cfg.identity()["backend"]  # resolved once; the manifest (JSON) holds the plain name
    assert isinstance(backend, Backend) and json.loads(json.dumps(cfg.identity()))["backend"] == "cpu"
    with pytest.raises(ValueError, match=r"cameras=\['bogus'\]: unknown camera"):
        DemoConfig(tasks=["reach"], cameras=["bogus"])
    with pytest.raises(ValueError, match=r"num_points must be a positive integer"):
        DemoConfig(tasks=["reach"], num_points=0)


def _settings(chain):
    """What a chain renders and samples: cameras, size, sites, colours, crop box, points."""
    from clar_rl.transforms import CropWorkspace, DepthToPointCloud, FarthestPointSample, RenderRGBD

    render, back, crop, fps = (next(t for t in chain.transforms if isinstance(t, cls))
                               for cls in (RenderRGBD, DepthToPointCloud, CropWorkspace, FarthestPointSample))
    return {"cameras": render.cameras, "size": (render.height, render.width), "sitegroup": render.sitegroup,
            "colors": back.colors, "low": crop.low.tolist(), "high": crop.high.tolist(), "table_z": crop.table_z,
            "num_points": fps.num_points}


def test_point_cloud_transforms_takes_the_spec_whole():
    from clar_rl.envs import workspace_for_task
    from clar_rl.transforms import point_cloud_transforms

    spec = CloudSpec(cameras=["corner2"], height=24, width=32, num_points=48, crop={"low": [-0.4, 0.3, 0.0]},
                     sitegroup=[0, 0, 0, 0, 0, 0], colors=True)
    chain = point_cloud_transforms("reach", spec, device="cpu")
    box = workspace_for_task("reach")
    expected = {"cameras": ["corner2"], "size": (24, 32), "sitegroup": (0, 0, 0, 0, 0, 0), "colors": True,
                "low": pytest.approx([-0.4, 0.3, 0.0]), "high": pytest.approx(list(box["high"])),
                "table_z": box["table_z"], "num_points": 48}
    assert _settings(chain) == expected
    # the loose settings are gone: a camera list where the spec belongs is refused, naming the form
    with pytest.raises(TypeError, match=r"one CloudSpec.*CloudSpec\(cameras=.*got list"):
        point_cloud_transforms("reach", ["corner2"])


def test_task_pool_and_eval_pool_carry_the_spec(tmp_path):
    from clar_rl.rollout import TaskPool, _renderer
    from clar_rl.stages.bc import BCConfig
    from clar_rl.stages.bc._training import make_eval_pool

    spec = CloudSpec(height=24, width=24, num_points=32)
    backend = Backend.parse(DEFAULT_BACKEND, ["reach"], "cpu")
    with TaskPool(["reach"], cloud=spec, backend=backend, max_steps=2, device="cpu") as pool:
        assert pool.cloud is spec and _renderer(pool.chains["reach"]).height == 24
        assert pool.backend is backend and pool.backend == "cpu" and pool.backend.requested == "auto"
    with pytest.raises(TypeError, match=r"backend must be a Backend.*Backend.parse\('auto', tasks, device\)"):
        TaskPool(["reach"], cloud=spec, backend="auto")
    # the evaluation pool: the demos' cloud as recorded (here: no sites), the run's eval cameras
    from clar_rl.data.demos import DemoConfig

    stored = DemoConfig(tasks=["handle-press"], steps=20, cameras="corner", height=32, width=32, num_points=16,
                        sitegroup=[0] * 6, backend="cpu").identity()
    cfg = BCConfig(tasks=["handle-press"], demos=str(tmp_path / "d"), run_dir=str(tmp_path / "r"), eval_episodes=1,
                   eval_cameras=["corner2"], render_device="cpu", backend="cpu")
    with make_eval_pool(cfg, stored, cfg.tasks, Backend("cpu")) as pool:
        assert pool.cloud == CloudSpec(cameras=("corner2",), height=32, width=32, num_points=16, sitegroup=(0,) * 6)


# -- Backend -----------------------------------------------------------------------------------
def test_backend_is_checked_once_and_resolved_once(monkeypatch):
    import clar_rl.envs._scene as scene

    assert BACKEND_CHOICES == ("cpu", "warp", "auto") and DEFAULT_BACKEND in BACKEND_CHOICES
    with pytest.raises(ValueError, match=r"backend must be one of \('cpu', 'warp', 'auto'\), got 'gpu'"):
        Backend.check("gpu")
    with pytest.raises(ValueError, match=r"eval backend must be one of"):
        Backend.parse("gpu", ["reach"], name="eval backend")
    b = Backend.parse("auto", ["reach"], "cpu")
    assert b == "cpu" and isinstance(b, str) and b.requested == "auto" and repr(b) == "'cpu'"
    assert json.dumps({"backend": b}) == '{"backend": "cpu"}'
    assert Backend.parse("auto", ["reach", "lever-pull"], "cuda:0") == "warp"
    monkeypatch.setattr(scene, "default_render_device", lambda: "cuda")  # device=None: where Warp would run
    assert Backend.parse("auto", ["reach"]) == "warp"
    w = Backend.parse("warp", "reach")
    assert (w, w.requested) == ("warp", "warp") and Backend.check(w) == "warp"
    again = pickle.loads(pickle.dumps(b))
    assert (again, again.requested, type(again)) == ("cpu", "auto", Backend)


def test_backend_refuses_warp_for_unported_tasks(monkeypatch):
    import clar_rl.envs.warp._tasks as wt

    monkeypatch.delitem(wt.WARP_TASKS, "hammer")
    with pytest.raises(ValueError, match=r"backend='warp': task\(s\) \['hammer'\] are not ported.*ported: reach"):
        Backend.parse("warp", ["reach", "hammer"])
    assert Backend.parse("auto", ["reach", "hammer"], "cuda:0") == "cpu"  # one backend per batch


def test_configs_check_the_backend_where_it_enters():
    from clar_rl.data.demos import DemoConfig
    from clar_rl.data import PretrainDataConfig
    from clar_rl.stages.bc import BCConfig

    for make in (lambda b: DemoConfig(tasks=["reach"], backend=b), lambda b: BCConfig(backend=b),
                 lambda b: PretrainDataConfig(tasks=("reach",), backend=b)):
        with pytest.raises(ValueError, match=r"backend must be one of \('cpu', 'warp', 'auto'\), got 'gpu'"):
            make("gpu")
        assert make("warp").backend == "warp"
    # one default everywhere
    assert DemoConfig(tasks=["reach"]).backend == BCConfig().backend == PretrainDataConfig(tasks=("reach",)).backend \
        == DEFAULT_BACKEND


def test_metaworld_env_takes_a_bare_camera_name():
    from clar_rl.envs import make_metaworld_env

    env = make_metaworld_env("reach", cameras="corner")  # was split into letters: unknown camera 'c'
    assert env.cameras == ("corner",)
    with pytest.raises(ValueError, match=r"lists \['corner'\] more than once"):
        make_metaworld_env("reach", cameras=["corner", "corner"])
