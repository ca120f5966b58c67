import json

import numpy as np
import onnx
import pytest

import himha_net
import make_test_policy

EXPECTED_METADATA_KEYS = [
    "contract_version", "variant", "obs_dim", "history_len", "history_order", "joint_names",
    "default_joint_pos_rad", "action_scale", "kp", "kd", "policy_rate_hz", "obs_scales",
    "clip_obs", "clip_actions", "est_vel_scale",
]


@pytest.fixture(scope="module")
def params46():
    return make_test_policy.make_params(46, 6, 123)


def test_param_names_match_himloco_state_dict():
    assert himha_net.param_names() == [
        "estimator.encoder.0.weight", "estimator.encoder.0.bias",
        "estimator.encoder.2.weight", "estimator.encoder.2.bias",
        "estimator.encoder.4.weight", "estimator.encoder.4.bias",
        "actor.0.weight", "actor.0.bias", "actor.2.weight", "actor.2.bias",
        "actor.4.weight", "actor.4.bias", "actor.6.weight", "actor.6.bias",
    ]
    shapes = himha_net.expected_shapes(46, 6)
    assert shapes["estimator.encoder.0.weight"] == (128, 276)
    assert shapes["estimator.encoder.4.weight"] == (19, 64)
    assert shapes["actor.0.weight"] == (512, 65)
    assert shapes["actor.6.weight"] == (12, 128)


@pytest.mark.parametrize("n,h", [(46, 6), (45, 6), (46, 5)])
def test_infer_dims(n, h):
    p = make_test_policy.make_params(n, h, 1)
    assert himha_net.infer_dims(p) == (n, h)


def test_smaller_actor_accepted_and_exported(tmp_path):
    rng = np.random.default_rng(5)
    p = dict(make_test_policy.make_params(46, 6, 2))
    dims = [65, 128, 64, 32, 12]
    for i, layer in enumerate(himha_net.ACTOR_LAYERS):
        p[f"{layer}.weight"] = (rng.standard_normal((dims[i + 1], dims[i])) / np.sqrt(dims[i])).astype(np.float32)
        p[f"{layer}.bias"] = np.zeros(dims[i + 1], np.float32)
    assert himha_net.infer_dims(p) == (46, 6)
    model = himha_net.build_onnx(p, himha_net.default_metadata(46, 6), 46, 6)
    x = rng.normal(0, 0.5, 276).astype(np.float32)
    a_ref, v_ref = himha_net.forward(p, x)
    a, v = himha_net.run_onnxruntime(model, x)
    np.testing.assert_allclose(a, a_ref, atol=1e-5)
    np.testing.assert_allclose(v, v_ref, atol=1e-5)
    p["actor.4.weight"] = np.zeros((32, 60), np.float32)
    with pytest.raises(himha_net.ShapeError, match=r"actor.4.weight is \(32, 60\), expected \(32, 64\)"):
        himha_net.infer_dims(p)


def test_infer_dims_refuses_inconsistent_shapes(params46):
    p = dict(params46)
    p["estimator.encoder.0.weight"] = p["estimator.encoder.0.weight"][:, :275]
    with pytest.raises(himha_net.ShapeError, match="275.*not a multiple of N = 46"):
        himha_net.infer_dims(p)
    p = dict(params46)
    p["actor.2.weight"] = np.zeros((256, 500), np.float32)
    with pytest.raises(himha_net.ShapeError, match=r"actor.2.weight is \(256, 500\), expected \(256, 512\)"):
        himha_net.infer_dims(p)
    p = dict(params46)
    del p["actor.6.bias"]
    with pytest.raises(himha_net.ShapeError, match="missing parameters: actor.6.bias"):
        himha_net.infer_dims(p)


def _manual_forward(p, x, n):
    """Straightforward restatement of the contract, independent of himha_net.forward."""
    def lin(name, v):
        return p[name + ".weight"].astype(np.float64) @ v + p[name + ".bias"]

    def elu(v):
        return np.where(v > 0, v, np.exp(v) - 1)

    e = elu(lin("estimator.encoder.2", elu(lin("estimator.encoder.0", x))))
    e = lin("estimator.encoder.4", e)
    vel, z = e[:3], e[3:]
    z = z / max(np.linalg.norm(z), 1e-12)
    a = np.concatenate([x[:n], vel, z])
    a = elu(lin("actor.0", a))
    a = elu(lin("actor.2", a))
    a = elu(lin("actor.4", a))
    return lin("actor.6", a), vel


def test_forward_matches_contract(params46):
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = rng.normal(0, 1, 276)
        a, v = himha_net.forward(params46, x)
        a2, v2 = _manual_forward(params46, x, 46)
        assert a.shape == (12,) and v.shape == (3,)
        np.testing.assert_allclose(a, a2, atol=1e-12)
        np.testing.assert_allclose(v, v2, atol=1e-12)


def test_forward_uses_newest_step_as_actor_input(params46):
    # changing only the oldest step must change actions only through the encoder, i.e. the
    # actor's direct input is obs_history[0:N]
    x = np.zeros(276)
    x[:46] = 0.5
    a_ref, _ = himha_net.forward(params46, x)
    p = dict(params46)
    w = p["actor.0.weight"].copy()
    w[:, :46] = 0.0  # remove the direct path of the current observation
    p["actor.0.weight"] = w
    a_no_direct, _ = himha_net.forward(p, x)
    assert np.max(np.abs(a_ref - a_no_direct)) > 1e-3


def test_onnx_matches_forward(params46):
    meta = himha_net.default_metadata(46, 6)
    model = himha_net.build_onnx(params46, meta, 46, 6)
    rng = np.random.default_rng(5)
    for scale in (0.0, 0.1, 1.0, 3.0):
        x = rng.normal(0, scale, 276).astype(np.float32)
        a, v = himha_net.forward(params46, x)
        oa, ov = himha_net.run_onnxruntime(model, x)
        np.testing.assert_allclose(oa, a, atol=5e-6)
        np.testing.assert_allclose(ov, v, atol=5e-6)


def test_onnx_latent_norm_floor(params46):
    # zero latent (weights and biases of outputs 3..18 zero): z = 0 / max(0, 1e-12) = 0, finite
    p = dict(params46)
    w = p["estimator.encoder.4.weight"].copy()
    b = p["estimator.encoder.4.bias"].copy()
    w[3:] = 0.0
    b[3:] = 0.0
    p["estimator.encoder.4.weight"], p["estimator.encoder.4.bias"] = w, b
    model = himha_net.build_onnx(p, himha_net.default_metadata(46, 6), 46, 6)
    x = np.linspace(-1, 1, 276).astype(np.float32)
    a, v = himha_net.forward(p, x)
    oa, ov = himha_net.run_onnxruntime(model, x)
    assert np.all(np.isfinite(oa))
    np.testing.assert_allclose(oa, a, atol=5e-6)
    np.testing.assert_allclose(ov, v, atol=5e-6)


def test_onnx_structure_and_metadata(params46):
    meta = himha_net.default_metadata(46, 6)
    model = himha_net.build_onnx(params46, meta, 46, 6)
    assert model.producer_name == "himha"
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [17]
    assert model.ir_version == 8
    g = model.graph
    assert [i.name for i in g.input] == ["obs_history"]
    assert [d.dim_value for d in g.input[0].type.tensor_type.shape.dim] == [1, 276]
    assert g.input[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    outs = {o.name: [d.dim_value for d in o.type.tensor_type.shape.dim] for o in g.output}
    assert outs == {"actions": [1, 12], "est_vel": [1, 3]}
    ops = {n.op_type for n in g.node}
    assert {"Gemm", "Elu", "Slice", "ReduceL2", "Max", "Div", "Concat"} <= ops
    assert [p.key for p in model.metadata_props] == ["himha.metadata"]
    parsed = json.loads(model.metadata_props[0].value)
    assert list(parsed) == EXPECTED_METADATA_KEYS
    assert parsed == meta


def test_default_metadata_values():
    m = himha_net.default_metadata(45, 6)
    assert m["variant"] == "himloco" and m["obs_dim"] == 45 and m["history_len"] == 6
    m = himha_net.default_metadata(46, 6)
    assert m == {
        "contract_version": 1, "variant": "himha", "obs_dim": 46, "history_len": 6,
        "history_order": "newest_first",
        "joint_names": ["FL_hip", "FL_thigh", "FL_calf", "FR_hip", "FR_thigh", "FR_calf",
                        "RL_hip", "RL_thigh", "RL_calf", "RR_hip", "RR_thigh", "RR_calf"],
        "default_joint_pos_rad": [0.0, 0.8, -1.5, 0.0, 0.8, -1.5, 0.0, 0.8, -1.5, 0.0, 0.8, -1.5],
        "action_scale": 0.5, "kp": 40.0, "kd": 2.0, "policy_rate_hz": 50.0,
        "obs_scales": {"command": [2.0, 2.0, 0.25], "ang_vel": 0.25, "dof_pos": 1.0, "dof_vel": 0.05},
        "clip_obs": 100.0, "clip_actions": 100.0, "est_vel_scale": 2.0,
    }
    with pytest.raises(himha_net.ShapeError):
        himha_net.default_metadata(44, 6)


def test_build_onnx_refuses_mismatch(params46):
    with pytest.raises(himha_net.ShapeError, match="N = 46, H = 6 but N = 45"):
        himha_net.build_onnx(params46, None, 45, 6)
    meta = himha_net.default_metadata(46, 6)
    meta["history_len"] = 5
    with pytest.raises(himha_net.ShapeError, match="history_len = 5"):
        himha_net.build_onnx(params46, meta, 46, 6)


def test_build_onnx_without_metadata(params46):
    model = himha_net.build_onnx(params46, None, 46, 6)
    assert len(model.metadata_props) == 0
    assert himha_net.read_metadata(model) is None
