"""ONNX export of the actor: valid model, onnxruntime == torch, metadata, layout check."""

import copy
import dataclasses
import json
import math

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from marlcc.shared import policy_meta
from marlcc.shared.observation import LAYOUT, Feature, ObservationLayout
from marlcc.trainer import export
from marlcc.trainer.algos.ppo import Actor


@pytest.fixture(scope="module")
def trained_like_actor() -> Actor:
    """An actor with non-trivial weights and observation statistics (as after training)."""
    torch.manual_seed(0)
    actor = Actor(LAYOUT.size, 2)
    actor.obs_norm.update(torch.randn(1000, LAYOUT.size) * 3.0 + 1.5)
    with torch.no_grad():
        for p in actor.net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return actor.eval()


@pytest.fixture(scope="module")
def exported(trained_like_actor, tmp_path_factory):
    path = tmp_path_factory.mktemp("onnx") / "policy.onnx"
    return export.export_actor(trained_like_actor, path, "testbed", "marlcc", [1.5, 2.0], commit="abc123")


def test_the_model_is_one_valid_file(exported):
    onnx.checker.check_model(str(exported), full_check=True)
    assert sorted(p.name for p in exported.parent.iterdir()) == ["policy.onnx"]
    model = onnx.load(str(exported), load_external_data=False)
    assert [i.name for i in model.graph.input] == ["obs"]
    assert [o.name for o in model.graph.output] == ["action"]
    dims = model.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param and dims[1].dim_value == LAYOUT.size


def test_onnxruntime_matches_torch_on_10000_observations(trained_like_actor, exported):
    check = export.export_check(trained_like_actor, exported, count=10_000)
    assert check.ok, check
    assert check.onnx_error <= 2.0 * check.torch_error + 1e-6 and check.onnx_vs_torch < 1e-3


def test_the_export_check_catches_a_model_that_is_not_the_actor(trained_like_actor, exported):
    other = copy.deepcopy(trained_like_actor)
    with torch.no_grad():
        other.net[-1].bias.add_(1e-3)  # a last-layer offset of 1e-3 before the squashing
    check = export.export_check(other, exported, count=1_000)
    assert not check.ok and check.onnx_error > 1e-4


def test_outputs_are_bounded_and_depend_on_the_input(exported):
    session, _ = export.load_policy(exported)
    obs = 50.0 * np.random.default_rng(1).standard_normal((256, LAYOUT.size)).astype(np.float32)
    act = session.run(["action"], {"obs": obs})[0]
    assert act.shape == (256, 2) and act.dtype == np.float32
    assert np.all(np.abs(act) <= 1.0)
    assert act.std(0).min() > 1e-3


def test_metadata_is_there(exported):
    meta = {p.key: p.value for p in onnx.load(str(exported)).metadata_props}
    assert meta[policy_meta.LAYOUT_VERSION] == LAYOUT.version
    assert meta[policy_meta.LAYOUT_HASH] == LAYOUT.hash
    assert meta[policy_meta.SCENARIO] == "testbed"
    assert meta[policy_meta.ALGORITHM] == "marlcc"
    assert json.loads(meta[policy_meta.ACTION_SCALE]) == [1.5, 2.0]
    assert meta[policy_meta.SOURCE_COMMIT] == "abc123"
    _, scale = export.load_policy(exported)
    assert scale == [1.5, 2.0]


def test_a_layout_mismatch_is_refused_with_a_clear_message(exported):
    meta = ort.InferenceSession(str(exported)).get_modelmeta().custom_metadata_map
    renamed = dataclasses.replace(LAYOUT.features[0], name="own_speed_mps")
    other = ObservationLayout(version=LAYOUT.version, features=(renamed, *LAYOUT.features[1:]))
    with pytest.raises(policy_meta.PolicyMetadataError, match=f"trained with layout 1.0 \\(hash {LAYOUT.hash}\\)"):
        policy_meta.check_metadata(meta, other)
    bumped = ObservationLayout(version="9.9", features=(*LAYOUT.features, Feature("extra", "1", 1.0, "new")))
    with pytest.raises(policy_meta.PolicyMetadataError, match="this code builds layout 9.9"):
        policy_meta.check_metadata(meta, bumped)
    assert policy_meta.check_metadata(meta) == [1.5, 2.0]


def test_missing_or_bad_metadata_is_refused():
    good = export.metadata("testbed", "marlcc", [1.0, 1.0], "c")
    with pytest.raises(policy_meta.PolicyMetadataError, match="lacks \\['marlcc.layout_hash'\\]"):
        policy_meta.check_metadata({k: v for k, v in good.items() if k != policy_meta.LAYOUT_HASH})
    with pytest.raises(policy_meta.PolicyMetadataError, match="2 positive numbers"):
        policy_meta.check_metadata({**good, policy_meta.ACTION_SCALE: "[1.0]"})


def test_an_actor_of_the_wrong_width_is_refused(tmp_path):
    with pytest.raises(ValueError, match="actor takes 10 inputs"):
        export.export_actor(Actor(10, 2), tmp_path / "bad.onnx", "testbed", "marlcc", [1.0, 1.0])


def test_the_interface_travels_and_the_car_refuses_an_ablation():
    good = export.metadata("testbed", "marlcc", [1.0, 1.0], "c")
    assert policy_meta.interface(good) == policy_meta.VEHICLE_INTERFACE
    policy_meta.check_deployable(good)
    raw = export.metadata("testbed", "marlcc_nodgc", [1.0, 1.0], "c",
                          policy_meta.PolicyInterface("raw", "belief", True))
    assert policy_meta.interface(raw).action_space == "raw"
    with pytest.raises(policy_meta.PolicyMetadataError, match="differs from what this runtime implements"):
        policy_meta.check_deployable(raw)
    with pytest.raises(policy_meta.PolicyMetadataError, match="expected one of"):
        policy_meta.interface({**good, policy_meta.OBSERVATION_SOURCE: "oracle"})


def _observation(speed: float, present: float, gap: float, closing: float, conflict: float = 10.0,
                 other: float = 10.0, other_speed: float = 0.0) -> torch.Tensor:
    obs = torch.zeros(LAYOUT.size)
    for name, value in (("own_speed", speed), ("ahead_present", present), ("ahead_gap", gap),
                        ("ahead_closing_speed", closing), ("conflict_distance", conflict),
                        ("conflict_other_distance", other), ("conflict_other_speed", other_speed)):
        obs[LAYOUT.index(name)] = value / LAYOUT.features[LAYOUT.index(name)].scale
    return obs


def test_the_safety_layer_brakes_for_a_stopped_car_and_travels_in_the_model(trained_like_actor, tmp_path):
    """The exported policy contains the safety layer: onnxruntime equals torch with it, a stopped car close
    ahead, or a crossing the car must yield at, makes the along-track action braking whatever the network says,
    and open road leaves it."""
    from marlcc.trainer.algos.ppo import SafetyLayer

    actor = Actor(LAYOUT.size, 2, safety=SafetyLayer(0.15, 0.3, 2.0, 3.0, 0.5, 1.0))
    actor.load_state_dict({**trained_like_actor.state_dict(), "safety.params": actor.safety.params}, strict=True)
    actor.eval()
    close = _observation(0.9, 1.0, 0.3, 0.9)
    following = _observation(0.9, 1.0, 0.8, 0.0)
    free = _observation(0.9, 0.0, 4.5, 0.0)
    crossing = _observation(0.9, 0.0, 4.5, 0.0, conflict=0.8, other=0.3, other_speed=0.9)  # the other is first
    first = _observation(0.9, 0.0, 4.5, 0.0, conflict=0.3, other=0.8, other_speed=0.9)  # this car is first
    obs = torch.stack([close, following, free, crossing, first])
    push = torch.ones(5, 2)
    out = actor.constrain(obs, push)
    assert out[0, 0] == -1.0 and 0.0 < out[1, 0] < 1.0 and out[2, 0] == 1.0
    assert out[3, 0] == -1.0 and out[4, 0] == 1.0
    assert torch.equal(out[:, 1], push[:, 1])  # the lateral action is untouched
    path = export.export_actor(actor, tmp_path / "safe.onnx", "testbed", "marlcc", [3.0, 1.5], commit="abc")
    assert export.export_check(actor, path, count=10_000).ok
    session, _ = export.load_policy(path)
    got = session.run(["action"], {"obs": obs.numpy()})[0]
    assert got[0, 0] == pytest.approx(-1.0) and np.allclose(got, actor(obs).detach().numpy(), atol=1e-6)


def test_the_barrier_is_one_function_on_numpy_and_torch():
    from marlcc.shared import features

    rng = np.random.default_rng(3)
    gap, closing, speed = rng.uniform(0, 3, 100), rng.uniform(-1, 1, 100), rng.uniform(0, 1.5, 100)
    present = (rng.uniform(size=100) > 0.3).astype(float)
    a = features.barrier_accel_limit(gap, closing, speed, present, 0.15, 0.3, 2.0)
    b = features.barrier_accel_limit(*(torch.tensor(x) for x in (gap, closing, speed, present)), 0.15, 0.3, 2.0)
    assert np.allclose(a, b.numpy())
    # the barrier itself: dh/dt = -closing - T a_max = -rate h where a car is ahead
    h = gap - 0.15 - 0.3 * speed
    assert np.allclose((-closing - 0.3 * a)[present > 0.5], (-2.0 * h)[present > 0.5])
    assert np.all(a[present < 0.5] >= 1e3 - 1e-9)


def test_the_lateral_barrier_keeps_the_car_in_its_lane():
    """Near the left wall the layer refuses a push further left (the assist's share counted) and allows a
    push back; in the middle of the lane at rest it leaves moderate actions alone."""
    from marlcc.trainer.algos.ppo import SafetyLayer

    layer = SafetyLayer(0.15, 0.3, 2.0, 3.0, 0.5, 1.0, lateral_scale_mps2=1.5, lane_limit_m=0.17,
                        ref_offset_m=0.13, assist=1.0)
    drifting = _observation(0.9, 0.0, 4.5, 0.0)
    drifting[LAYOUT.index("own_lateral_offset")] = 0.16 / 0.3
    drifting[LAYOUT.index("own_heading_error")] = 0.3 / 0.5  # heading towards the wall at 0.9 m/s
    centred = _observation(0.9, 0.0, 4.5, 0.0)
    out = layer(torch.stack([drifting, drifting, centred]), torch.tensor([[0.0, 1.0], [0.0, -1.0], [0.0, 0.3]]))
    from marlcc.shared import features

    d, d_dot = 0.16, 0.9 * math.sin(0.3)
    total = 1.5 * out[0, 1] + features.lane_keeping_accel(d, d_dot)  # what the car applies: policy + assist
    _, upper = features.lateral_barrier_bounds(d, d_dot, 0.17, 0.3, 2.0)
    assert total <= upper + 1e-5 and upper < 0.0  # a full push left ends as the barrier's push right
    assert -1.0 < out[1, 1] < 0.0  # a push back is allowed, short of overshooting into the other wall
    assert out[2, 1] == pytest.approx(0.3)


def test_the_speed_cap_brakes_a_car_above_it_and_travels_in_the_model(trained_like_actor, tmp_path):
    """With max_speed_mps the layer lets a car below the cap accelerate less the closer it is, brakes one above
    it, on open road; onnxruntime equals torch. A layer saved before the cap (11 values) loads without one."""
    from marlcc.shared import features
    from marlcc.trainer.algos.ppo import SafetyLayer, actor_from_checkpoint

    layer = SafetyLayer(0.15, 0.6, 2.0, 3.0, 0.5, 1.0, max_speed_mps=1.0)
    slow, near, fast = (_observation(v, 0.0, 4.5, 0.0) for v in (0.5, 0.95, 1.2))
    out = layer(torch.stack([slow, near, fast]), torch.ones(3, 2))[:, 0]
    expected = [features.speed_barrier_accel_limit(v, 1.0, 2.0) / 3.0 for v in (0.5, 0.95, 1.2)]  # 3 m/s^2 scale
    assert out.tolist() == pytest.approx(expected, abs=1e-3)  # 2 (1.0 - v): 1/3, 1/30, -2/15
    assert out[0] > out[1] > 0.0 > out[2]
    assert SafetyLayer(0.15, 0.6, 2.0, 3.0, 0.5, 1.0)(fast.unsqueeze(0), torch.ones(1, 2))[0, 0] == 1.0
    actor = Actor(LAYOUT.size, 2, safety=layer)
    actor.load_state_dict({**trained_like_actor.state_dict(), "safety.params": layer.params}, strict=True)
    actor.eval()
    obs = torch.stack([slow, near, fast])
    path = export.export_actor(actor, tmp_path / "capped.onnx", "testbed", "marlcc", [3.0, 1.5], commit="abc")
    session, _ = export.load_policy(path)
    assert np.allclose(session.run(["action"], {"obs": obs.numpy()})[0], actor(obs).detach().numpy(), atol=1e-4)
    old = {f"actor.{k}": v for k, v in actor.state_dict().items()}
    old["actor.safety.params"] = layer.params[:11].clone()
    loaded = actor_from_checkpoint({"dims": {"obs": LAYOUT.size, "action": 2}, "args": {}, "agent": old})
    assert loaded.safety.values["max_speed_mps"] == SafetyLayer.NO_SPEED_CAP
