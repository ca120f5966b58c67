"""The committed test policies, golden vectors and broken fixtures."""

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest

import himha_net
import make_test_policy
from conftest import REPO_ROOT

FIXTURES = REPO_ROOT / "tests" / "fixtures"
TOL = 1e-5  # what the service's tests use

HIMHA_METADATA_JSON = (
    '{"contract_version": 1, "variant": "himha", "obs_dim": 46, "history_len": 6, '
    '"history_order": "newest_first", "joint_names": ["FL_hip", "FL_thigh", "FL_calf", "FR_hip", '
    '"FR_thigh", "FR_calf", "RL_hip", "RL_thigh", "RL_calf", "RR_hip", "RR_thigh", "RR_calf"], '
    '"default_joint_pos_rad": [0.0, 0.8, -1.5, 0.0, 0.8, -1.5, 0.0, 0.8, -1.5, 0.0, 0.8, -1.5], '
    '"action_scale": 0.5, "kp": 40.0, "kd": 2.0, "policy_rate_hz": 50.0, "obs_scales": '
    '{"command": [2.0, 2.0, 0.25], "ang_vel": 0.25, "dof_pos": 1.0, "dof_vel": 0.05}, '
    '"clip_obs": 100.0, "clip_actions": 100.0, "est_vel_scale": 2.0}'
)


@pytest.fixture(scope="module")
def regenerated():
    return make_test_policy.all_outputs(["himha", "himloco", "broken"])


def test_regeneration_reproduces_committed_files(regenerated):
    # 2 networks + 2 golden files + the broken models
    assert len(regenerated) == 4 + len(make_test_policy.BROKEN)
    for rel, data in regenerated.items():
        path = REPO_ROOT / rel
        assert path.exists(), f"{rel} not committed"
        assert make_test_policy.same_content(rel, path.read_bytes(), data), \
            f"{rel} differs from what tools/make_test_policy.py generates"


def test_regenerated_golden_values_equal_committed(regenerated):
    for variant, rel in make_test_policy.GOLDEN_PATHS.items():
        committed = json.loads((REPO_ROOT / rel).read_text())
        fresh = json.loads(regenerated[rel])
        assert len(committed["cases"]) == len(fresh["cases"])
        for c, f in zip(committed["cases"], fresh["cases"]):
            assert c["name"] == f["name"]
            assert c["obs_history"] == f["obs_history"]  # inputs bit-identical
            np.testing.assert_allclose(c["actions"], f["actions"], rtol=0, atol=1e-12)
            np.testing.assert_allclose(c["est_vel"], f["est_vel"], rtol=0, atol=1e-12)


@pytest.mark.parametrize("variant,obs_dim", [("himha", 46), ("himloco", 45)])
def test_committed_model_matches_golden(variant, obs_dim):
    golden = json.loads((REPO_ROOT / make_test_policy.GOLDEN_PATHS[variant]).read_text())
    model_path = REPO_ROOT / golden["model"]
    assert golden["model"] == make_test_policy.MODEL_PATHS[variant]
    assert golden["obs_dim"] == obs_dim and golden["history_len"] == 6
    cases = golden["cases"]
    assert len(cases) >= 8
    names = [c["name"] for c in cases]
    assert "all_zeros" in names and "small_random" in names and "realistic_walking" in names
    assert any(max(abs(v) for v in c["obs_history"]) == 100.0 for c in cases)  # a clipped entry
    sess = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
    worst = 0.0
    for c in cases:
        x = np.asarray(c["obs_history"], dtype=np.float32)
        assert x.shape == (obs_dim * 6,)
        assert np.array_equal(x.astype(np.float64), np.asarray(c["obs_history"]))  # f32-exact
        actions, est_vel = sess.run(["actions", "est_vel"], {"obs_history": x.reshape(1, -1)})
        assert actions.shape == (1, 12) and est_vel.shape == (1, 3)
        worst = max(worst, float(np.max(np.abs(actions[0] - c["actions"]))),
                    float(np.max(np.abs(est_vel[0] - c["est_vel"]))))
    assert worst < TOL / 3, f"{variant}: worst |onnxruntime - golden| = {worst}"


def test_golden_zero_case_is_zero_input():
    golden = json.loads((FIXTURES / "himha_test_golden.json").read_text())
    zero = next(c for c in golden["cases"] if c["name"] == "all_zeros")
    assert zero["obs_history"] == [0.0] * 276


def test_himha_test_policy_metadata_exact():
    m = onnx.load(str(REPO_ROOT / "policies" / "himha_test.onnx"))
    assert m.producer_name == "himha"
    assert [(p.key, p.value) for p in m.metadata_props] == [("himha.metadata", HIMHA_METADATA_JSON)]
    sess = ort.InferenceSession(str(REPO_ROOT / "policies" / "himha_test.onnx"),
                                providers=["CPUExecutionProvider"])
    assert sess.get_modelmeta().custom_metadata_map == {"himha.metadata": HIMHA_METADATA_JSON}
    m45 = onnx.load(str(FIXTURES / "himloco_test.onnx"))
    meta45 = himha_net.read_metadata(m45)
    assert meta45["variant"] == "himloco" and meta45["obs_dim"] == 45


def _io(path):
    s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return ({i.name: i.shape for i in s.get_inputs()}, {o.name: o.shape for o in s.get_outputs()},
            s.get_modelmeta().custom_metadata_map)


def test_broken_fixtures():
    good_meta = json.loads(HIMHA_METADATA_JSON)

    ins, outs, meta = _io(FIXTURES / "bad_input_size.onnx")
    assert ins == {"obs_history": [1, 275]} and outs == {"actions": [1, 12], "est_vel": [1, 3]}
    assert json.loads(meta["himha.metadata"]) == good_meta

    ins, outs, meta = _io(FIXTURES / "missing_est_vel.onnx")
    assert ins == {"obs_history": [1, 276]} and outs == {"actions": [1, 12]}
    assert json.loads(meta["himha.metadata"]) == good_meta

    ins, outs, meta = _io(FIXTURES / "wrong_joint_order.onnx")
    assert ins == {"obs_history": [1, 276]} and outs == {"actions": [1, 12], "est_vel": [1, 3]}
    wrong = json.loads(meta["himha.metadata"])
    assert wrong["joint_names"] == ["FR_hip", "FR_thigh", "FR_calf", "FL_hip", "FL_thigh", "FL_calf",
                                    "RR_hip", "RR_thigh", "RR_calf", "RL_hip", "RL_thigh", "RL_calf"]
    assert {k: v for k, v in wrong.items() if k != "joint_names"} == \
        {k: v for k, v in good_meta.items() if k != "joint_names"}

    ins, outs, meta = _io(FIXTURES / "no_metadata.onnx")
    assert ins == {"obs_history": [1, 276]} and outs == {"actions": [1, 12], "est_vel": [1, 3]}
    assert meta == {}
    assert len(onnx.load(str(FIXTURES / "no_metadata.onnx")).metadata_props) == 0


def test_nan_model_is_finite_until_docking():
    s = ort.InferenceSession(str(FIXTURES / "nan_when_docking.onnx"))
    x = np.zeros((1, 276), np.float32)
    assert np.isfinite(s.run(None, {"obs_history": x})[0]).all()
    x[0, 45] = 1.0
    assert np.isnan(s.run(None, {"obs_history": x})[0]).all()


def test_broken_models_compute_the_same_network():
    # apart from the deliberate defect, each broken model is the himha test network
    golden = json.loads((FIXTURES / "himha_test_golden.json").read_text())
    case = next(c for c in golden["cases"] if c["name"] == "realistic_walking")
    x = np.asarray(case["obs_history"], dtype=np.float32).reshape(1, -1)
    for name in ("wrong_joint_order", "no_metadata", "missing_est_vel"):
        s = ort.InferenceSession(str(FIXTURES / f"{name}.onnx"), providers=["CPUExecutionProvider"])
        a = s.run(["actions"], {"obs_history": x})[0][0]
        np.testing.assert_allclose(a, case["actions"], atol=TOL)


def test_weights_look_trained_scale():
    p = make_test_policy.make_params(46, 6, 46)
    for name in himha_net.param_names():
        if name.endswith(".weight"):
            std = float(np.std(p[name]))
            assert abs(std * np.sqrt(p[name].shape[1]) - 1.0) < 0.1, name
