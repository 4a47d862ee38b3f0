"""ONNX export of the actor: valid model, onnxruntime == torch, metadata, layout check."""

import dataclasses
import json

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
    assert export.max_deviation(trained_like_actor, exported, count=10_000) < 1e-5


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
