import json
import os
import pickle
import subprocess
import sys
import zipfile

import numpy as np
import pytest

import checkpoint_writer as W
import export_onnx as E
import himha_net
from conftest import REPO_ROOT, TOOLS

# One export CLI run on a test checkpoint; past this it counts as hung (killed, and fails).
EXPORT_TIMEOUT_S = 120


def _checkpoint(tmp_path, obs_dim=46, history_len=6, strided=True, name="model_1500.pt", **kw):
    sd = W.make_himloco_state_dict(obs_dim, history_len, **kw)
    if strided:
        # non-contiguous (transposed) storage with an offset and trailing junk, as torch writes
        # views such as w.t() or slices of a larger tensor
        sd["actor.2.weight"] = W.strided_view(sd["actor.2.weight"], offset=37, pad=11)
        sd["estimator.encoder.2.weight"] = W.strided_view(sd["estimator.encoder.2.weight"], offset=3)
    path = W.write_checkpoint(tmp_path / name, W.make_himloco_checkpoint(sd))
    return path, W.state_dict_arrays(sd)


@pytest.mark.parametrize("obs_dim,variant", [(46, "himha"), (45, "himloco")])
def test_round_trip(tmp_path, obs_dim, variant):
    ckpt, truth = _checkpoint(tmp_path, obs_dim)
    out = tmp_path / "policy.onnx"
    model, meta = E.export(ckpt, out)
    assert out.exists()
    assert meta["variant"] == variant and meta["obs_dim"] == obs_dim and meta["history_len"] == 6
    # metadata in the written file
    import onnx
    loaded = onnx.load(str(out))
    assert [p.key for p in loaded.metadata_props] == ["himha.metadata"]
    assert json.loads(loaded.metadata_props[0].value) == himha_net.default_metadata(obs_dim, 6)
    assert loaded.producer_name == "himha"
    # outputs equal the numpy forward pass on the original (true) parameters
    params = {k: truth[k] for k in himha_net.param_names()}
    rng = np.random.default_rng(obs_dim)
    for scale in (0.0, 0.2, 1.0, 2.0):
        x = rng.normal(0, scale, obs_dim * 6).astype(np.float32)
        a, v = himha_net.forward(params, x)
        oa, ov = himha_net.run_onnxruntime(out, x)
        np.testing.assert_allclose(oa, a, atol=1e-5)
        np.testing.assert_allclose(ov, v, atol=1e-5)


def test_reader_returns_every_tensor_exactly(tmp_path):
    ckpt, truth = _checkpoint(tmp_path)
    obj = E.load_checkpoint(ckpt)
    assert set(obj) == {"model_state_dict", "optimizer_state_dict",
                        "estimator_optimizer_state_dict", "iter", "infos"}
    assert obj["iter"] == 1500 and obj["infos"] is None
    sd = obj["model_state_dict"]
    assert list(sd) == list(truth)  # torch key order: std, estimator.*, actor.*, critic.*
    assert "critic.0.weight" in sd and "estimator.target.0.weight" in sd and "estimator.proto.weight" in sd
    for k, v in truth.items():
        assert sd[k].dtype == v.dtype and sd[k].shape == v.shape, k
        assert np.array_equal(sd[k], v), k
    assert sd._metadata["actor"] == {"version": 1}
    opt = obj["optimizer_state_dict"]
    assert opt["param_groups"][0]["betas"] == (0.9, 0.999)
    assert opt["state"][0]["step"].shape == ()


def test_strided_and_offset_tensors(tmp_path):
    storage = W.StorageRef(np.arange(100, dtype=np.float32) * 0.5)
    t1 = W.TensorRef(storage, 7, (3, 4), (1, 5))          # transposed-like view with offset
    t2 = W.TensorRef(storage, 60, (2, 3, 2), (13, 1, 4))  # 3-D, arbitrary strides
    t3 = W.TensorRef(storage, 99, (), ())                 # 0-d at the last element
    t4 = W.TensorRef(storage, 10, (5,), (0,))             # broadcast (stride 0)
    path = W.write_checkpoint(tmp_path / "s.pt", {"t1": t1, "t2": t2, "t3": t3, "t4": t4})
    with zipfile.ZipFile(path) as zf:  # one shared storage, written once
        assert [n for n in zf.namelist() if "/data/" in n] == ["s/data/0"]
    got = E.load_checkpoint(path)
    flat = np.arange(100, dtype=np.float32) * 0.5
    want1 = np.array([[flat[7 + i + 5 * j] for j in range(4)] for i in range(3)])
    np.testing.assert_array_equal(got["t1"], want1)
    want2 = np.array([[[flat[60 + 13 * a + b + 4 * c] for c in range(2)] for b in range(3)]
                      for a in range(2)])
    np.testing.assert_array_equal(got["t2"], want2)
    assert got["t3"].shape == () and got["t3"] == flat[99]
    np.testing.assert_array_equal(got["t4"], np.full(5, flat[10]))
    for k, t in (("t1", t1), ("t2", t2), ("t3", t3), ("t4", t4)):
        np.testing.assert_array_equal(got[k], t.to_numpy())
        assert got[k].flags["C_CONTIGUOUS"]


def test_out_of_range_view_refused(tmp_path):
    storage = W.StorageRef(np.zeros(10, dtype=np.float32))
    path = W.write_checkpoint(tmp_path / "o.pt", {"t": W.TensorRef(storage, 5, (3, 2), (2, 1))})
    with pytest.raises(E.CheckpointError, match="reaches element 10 of storage 0 which has only 10"):
        E.load_checkpoint(path)


def test_dtypes(tmp_path):
    vals = np.array([1.5, -2.25, 3.0e-3], dtype=np.float32)
    bf16 = (vals.view(np.uint32) >> 16).astype(np.uint16)  # truncated to bfloat16
    raw_pickle_obj = {"h": np.array([1.0, -0.5], dtype=np.float16), "d": np.array([2.0], np.float64),
                      "i": np.array([3, -4], np.int64)}
    path = W.write_checkpoint(tmp_path / "d.pt", raw_pickle_obj)
    got = E.load_checkpoint(path)
    assert got["h"].dtype == np.float16 and list(got["h"]) == [1.0, -0.5]
    assert got["d"].dtype == np.float64 and got["i"].dtype == np.int64 and list(got["i"]) == [3, -4]
    # bfloat16: decoded by shifting into the high half of a float32
    arr = E._decode_storage(bf16.tobytes(), "BFloat16Storage", big_endian=False)
    np.testing.assert_array_equal(arr, (bf16.astype(np.uint32) << 16).view(np.float32))
    assert arr[0] == 1.5 and arr[1] == -2.25
    # big-endian storage bytes
    arr = E._decode_storage(np.array([1.0, 2.0], ">f4").tobytes(), "FloatStorage", big_endian=True)
    assert list(arr) == [1.0, 2.0]


def test_refuses_inconsistent_shapes(tmp_path):
    sd = W.make_himloco_state_dict(46, 6)
    sd["estimator.encoder.0.weight"] = sd["estimator.encoder.0.weight"][:, :275].copy()
    path = W.write_checkpoint(tmp_path / "bad.pt", W.make_himloco_checkpoint(sd))
    with pytest.raises(E.CheckpointError, match=r"275 in-features, which is not a multiple of N = 46"):
        E.export(path, tmp_path / "x.onnx")
    assert not (tmp_path / "x.onnx").exists()

    sd = W.make_himloco_state_dict(46, 6)
    sd["actor.4.weight"] = np.zeros((128, 200), np.float32)
    path = W.write_checkpoint(tmp_path / "bad2.pt", W.make_himloco_checkpoint(sd))
    with pytest.raises(E.CheckpointError, match=r"actor.4.weight is \(128, 200\), expected \(128, 256\)"):
        E.export(path, tmp_path / "x.onnx")

    # N that is neither 45 nor 46
    sd = W.make_himloco_state_dict(48, 6)
    path = W.write_checkpoint(tmp_path / "bad3.pt", W.make_himloco_checkpoint(sd))
    with pytest.raises(E.CheckpointError, match="N = 48"):
        E.export(path, tmp_path / "x.onnx")

    sd = W.make_himloco_state_dict(46, 6)
    del sd["estimator.encoder.4.bias"]
    path = W.write_checkpoint(tmp_path / "bad4.pt", W.make_himloco_checkpoint(sd))
    with pytest.raises(E.CheckpointError, match="lacks estimator.encoder.4.bias"):
        E.export(path, tmp_path / "x.onnx")


def test_refuses_variant_and_history_mismatch(tmp_path):
    ckpt, _ = _checkpoint(tmp_path, 46, strided=False)
    with pytest.raises(E.CheckpointError, match="--variant himloco needs N = 45, but .* N = 46"):
        E.export(ckpt, tmp_path / "x.onnx", variant="himloco")
    with pytest.raises(E.CheckpointError, match="--history-len 5 .* H = 6"):
        E.export(ckpt, tmp_path / "x.onnx", history_len=5)
    model, meta = E.export(ckpt, tmp_path / "x.onnx", variant="himha", history_len=6)
    assert meta["variant"] == "himha"


def test_history_len_derived_from_shapes(tmp_path):
    ckpt, _ = _checkpoint(tmp_path, 45, history_len=5, strided=False)
    _, meta = E.export(ckpt, tmp_path / "h5.onnx")
    assert meta["history_len"] == 5 and meta["obs_dim"] == 45
    import onnxruntime as ort
    s = ort.InferenceSession(str(tmp_path / "h5.onnx"), providers=["CPUExecutionProvider"])
    assert s.get_inputs()[0].shape == [1, 225]


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_refuses_forbidden_global(tmp_path):
    marker = tmp_path / "pwned"
    payload = pickle.dumps({"model_state_dict": _Evil(marker)}, protocol=2)
    path = W.write_raw_checkpoint(tmp_path / "evil.pt", payload)
    with pytest.raises(E.CheckpointError, match=r"refusing to load global (posix|nt)\.system"):
        E.load_checkpoint(path)
    assert not marker.exists()
    with pytest.raises(E.CheckpointError, match="refusing"):
        E.export(path, tmp_path / "x.onnx")
    assert not marker.exists()


@pytest.mark.parametrize("module,name", [("builtins", "eval"), ("numpy", "load"),
                                         ("torch", "load"), ("torch._utils", "_rebuild_qtensor")])
def test_refuses_other_globals(tmp_path, module, name):
    payload = b"\x80\x02c" + f"{module}\n{name}\n".encode() + b"X\x01\x00\x00\x001\x85R."
    path = W.write_raw_checkpoint(tmp_path / "g.pt", payload)
    with pytest.raises(E.CheckpointError, match=f"refusing to load global {module}.{name}"):
        E.load_checkpoint(path)


def test_refuses_non_checkpoints(tmp_path):
    legacy = tmp_path / "legacy.pt"
    legacy.write_bytes(pickle.dumps({"a": 1}, protocol=2))
    with pytest.raises(E.CheckpointError, match="legacy"):
        E.load_checkpoint(legacy)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"hello")
    with pytest.raises(E.CheckpointError, match="not a zip"):
        E.load_checkpoint(junk)
    ts = tmp_path / "policy_1.pt"
    with zipfile.ZipFile(ts, "w") as zf:
        zf.writestr("policy_1/data.pkl", b"\x80\x02}.")
        zf.writestr("policy_1/constants.pkl", b"\x80\x02).")
        zf.writestr("policy_1/code/__torch__.py", b"")
    with pytest.raises(E.CheckpointError, match="TorchScript"):
        E.load_checkpoint(ts)
    missing = W.write_raw_checkpoint(
        tmp_path / "m.pt", b"\x80\x02(X\x07\x00\x00\x00storagectorch\nFloatStorage\nX\x01\x00\x00\x009"
                           b"X\x03\x00\x00\x00cpuK\x01tQ.")
    with pytest.raises(E.CheckpointError, match="storage 9 missing"):
        E.load_checkpoint(missing)


def test_bare_state_dict_accepted(tmp_path):
    sd = W.make_himloco_state_dict(46, 6)
    path = W.write_checkpoint(tmp_path / "sd.pt", sd)
    _, meta = E.export(path, tmp_path / "sd.onnx")
    assert meta["obs_dim"] == 46


def test_cli(tmp_path):
    ckpt, _ = _checkpoint(tmp_path, 46)
    out = tmp_path / "cli.onnx"
    r = subprocess.run([sys.executable, str(TOOLS / "export_onnx.py"), str(ckpt), "--out", str(out),
                        "--variant", "auto", "--history-len", "6"],
                       capture_output=True, text=True, cwd=REPO_ROOT,
                       timeout=EXPORT_TIMEOUT_S)
    assert r.returncode == 0, r.stderr
    assert "variant himha, N = 46, H = 6" in r.stdout and out.exists()
    r = subprocess.run([sys.executable, str(TOOLS / "export_onnx.py"), str(ckpt), "--out",
                        str(tmp_path / "no.onnx"), "--variant", "himloco"],
                       capture_output=True, text=True, cwd=REPO_ROOT,
                       timeout=EXPORT_TIMEOUT_S)
    assert r.returncode == 2 and "error:" in r.stderr and "N = 46" in r.stderr
    assert not (tmp_path / "no.onnx").exists()
