"""The ONNX policy on the car: a tiny model built with the onnx helper API (no torch), metadata checks."""


import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from marlcc.shared import policy_meta
from marlcc.shared.observation import LAYOUT
from marlcc.vehicle.policy import OnnxPolicy, PolicyError

SCALE = [2.0, 3.0]


def write_model(path, weights: np.ndarray, bias: np.ndarray, meta: dict[str, str] | None = None,
                input_name: str = policy_meta.INPUT_NAME) -> str:
    """action = tanh(obs @ W + b), obs [batch, 46] -> action [batch, 2], with the export metadata."""
    graph = helper.make_graph(
        [helper.make_node("MatMul", [input_name, "W"], ["h"]), helper.make_node("Add", ["h", "b"], ["pre"]),
         helper.make_node("Tanh", ["pre"], [policy_meta.OUTPUT_NAME])],
        "tiny_actor",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, ["batch", LAYOUT.size])],
        [helper.make_tensor_value_info(policy_meta.OUTPUT_NAME, TensorProto.FLOAT, ["batch", 2])],
        initializer=[numpy_helper.from_array(weights.astype(np.float32), "W"),
                     numpy_helper.from_array(bias.astype(np.float32), "b")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    if meta is None:
        meta = default_meta()
    for k, v in meta.items():
        model.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return str(path)


def default_meta() -> dict[str, str]:
    return policy_meta.make_metadata("testbed", "marlcc", SCALE, "test")


def tiny(tmp_path, rng, **kw) -> tuple[str, np.ndarray, np.ndarray]:
    W, b = rng.normal(0, 0.3, (LAYOUT.size, 2)), rng.normal(0, 0.1, 2)
    return write_model(tmp_path / "policy.onnx", W, b, **kw), W, b


def test_policy_runs_and_scales_the_action(tmp_path, rng):
    path, W, b = tiny(tmp_path, rng)
    policy = OnnxPolicy(path)
    assert policy.action_scale.tolist() == SCALE
    for _ in range(20):
        obs = rng.normal(0, 1, LAYOUT.size).astype(np.float32)
        expected = np.tanh(obs.astype(np.float64) @ W + b) * SCALE
        np.testing.assert_allclose(policy.virtual_control(obs), expected, atol=1e-5)
    assert policy.session.get_session_options().intra_op_num_threads == 1


def test_a_model_for_another_layout_is_refused_with_both_layouts_named(tmp_path, rng):
    meta = default_meta() | {policy_meta.LAYOUT_VERSION: "0.9", policy_meta.LAYOUT_HASH: "deadbeefdeadbeef"}
    path, _, _ = tiny(tmp_path, rng, meta=meta)
    with pytest.raises(PolicyError) as err:
        OnnxPolicy(path)
    msg = str(err.value)
    assert "layout mismatch" in msg and "0.9" in msg and "deadbeefdeadbeef" in msg and LAYOUT.hash in msg


@pytest.mark.parametrize("drop", [policy_meta.LAYOUT_HASH, policy_meta.ACTION_SCALE])
def test_a_model_without_the_metadata_is_refused(tmp_path, rng, drop):
    meta = {k: v for k, v in default_meta().items() if k != drop}
    path, _, _ = tiny(tmp_path, rng, meta=meta)
    with pytest.raises(PolicyError, match=drop):
        OnnxPolicy(path)


def test_wrong_input_name_and_missing_file_are_refused(tmp_path, rng):
    path, _, _ = tiny(tmp_path, rng, input_name="observation")
    with pytest.raises(PolicyError, match="expected input 'obs'"):
        OnnxPolicy(path)
    with pytest.raises(PolicyError, match="not found"):
        OnnxPolicy(tmp_path / "nope.onnx")


def test_an_ablation_model_is_refused_by_the_car(tmp_path, rng):
    meta = policy_meta.make_metadata("testbed", "marlcc_nodgc", SCALE, "test",
                                     policy_meta.PolicyInterface(action_space="raw"))
    path, _, _ = tiny(tmp_path, rng, meta=meta)
    with pytest.raises(PolicyError, match="differs from what this runtime implements"):
        OnnxPolicy(path)


def test_a_lane_keeping_mismatch_with_the_config_is_refused(tmp_path, rng):
    path, _, _ = tiny(tmp_path, rng)
    OnnxPolicy(path, lane_keeping_assist=True)
    with pytest.raises(PolicyError, match="lane_keeping_assist"):
        OnnxPolicy(path, lane_keeping_assist=False)
