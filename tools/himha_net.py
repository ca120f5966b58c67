"""HIM-HA / HIMLoco policy network: parameter layout, numpy reference forward pass, ONNX builder.

The network (see the policy contract in policies/README.md):

    encoder:  Linear(H*N, 128) ELU Linear(128, 64) ELU Linear(64, 19)
              vel = out[0:3]                       (raw, in units of lin_vel scale 2.0)
              z   = out[3:19] / max(||out[3:19]||_2, 1e-12)
    actor:    input = concat(obs_history[0:N], vel, z)      (obs_history is newest first)
              Linear(N+19, 512) ELU Linear(512, 256) ELU Linear(256, 128) ELU Linear(128, 12)
              no output activation; the three hidden widths (HIMLoco's 512, 256, 128) are read
              from the parameters, so a smaller actor exports too

Parameters use the names of a HIMLoco state dict, torch Linear layout (weight [out, in]):
``actor.{0,2,4,6}.{weight,bias}`` and ``estimator.encoder.{0,2,4}.{weight,bias}``.
"""

from __future__ import annotations

import json
from typing import Mapping

import numpy as np

CONTRACT_VERSION = 1
METADATA_KEY = "himha.metadata"
PRODUCER_NAME = "himha"
OPSET = 17
# IR version 8 is the one that goes with opset 17; every onnxruntime since 1.14 reads it.
IR_VERSION = 8

INPUT_NAME = "obs_history"
OUTPUT_ACTIONS = "actions"
OUTPUT_EST_VEL = "est_vel"

NUM_ACTIONS = 12
VEL_DIM = 3
LATENT_DIM = 16
ENCODER_OUT = VEL_DIM + LATENT_DIM  # 19
NORM_EPS = 1e-12

ENCODER_LAYERS = ("estimator.encoder.0", "estimator.encoder.2", "estimator.encoder.4")
ACTOR_LAYERS = ("actor.0", "actor.2", "actor.4", "actor.6")
ENCODER_HIDDEN = (128, 64)
ACTOR_HIDDEN = (512, 256, 128)

VARIANT_OBS_DIM = {"himha": 46, "himloco": 45}

POLICY_JOINT_NAMES = [
    "FL_hip", "FL_thigh", "FL_calf",
    "FR_hip", "FR_thigh", "FR_calf",
    "RL_hip", "RL_thigh", "RL_calf",
    "RR_hip", "RR_thigh", "RR_calf",
]
DEFAULT_JOINT_POS_RAD = [0.0, 0.8, -1.5] * 4


def param_names() -> list[str]:
    """The deployment-relevant state-dict keys, encoder first."""
    names = []
    for layer in ENCODER_LAYERS + ACTOR_LAYERS:
        names += [f"{layer}.weight", f"{layer}.bias"]
    return names


def expected_shapes(obs_dim: int, history_len: int,
                    actor_hidden=ACTOR_HIDDEN) -> dict[str, tuple[int, ...]]:
    """Shape of every parameter for a network with one-step size N, history length H and the
    actor's three hidden widths (HIMLoco's 512, 256, 128 by default)."""
    enc = [history_len * obs_dim, *ENCODER_HIDDEN, ENCODER_OUT]
    act = [obs_dim + VEL_DIM + LATENT_DIM, *actor_hidden, NUM_ACTIONS]
    shapes: dict[str, tuple[int, ...]] = {}
    for layers, dims in ((ENCODER_LAYERS, enc), (ACTOR_LAYERS, act)):
        for i, layer in enumerate(layers):
            shapes[f"{layer}.weight"] = (dims[i + 1], dims[i])
            shapes[f"{layer}.bias"] = (dims[i + 1],)
    return shapes


class ShapeError(ValueError):
    """The parameters do not form a HIM-HA/HIMLoco network."""


def infer_dims(params: Mapping[str, np.ndarray]) -> tuple[int, int]:
    """Derive (N, H) from the parameter shapes and check every shape against them.

    N = in-features of actor.0 minus 19 (velocity 3 + latent 16);
    H = in-features of estimator.encoder.0 divided by N (must divide exactly).
    Raises ShapeError with a message naming the offending tensors.
    """
    missing = [k for k in param_names() if k not in params]
    if missing:
        raise ShapeError(f"missing parameters: {', '.join(missing)}")
    a0 = np.shape(params["actor.0.weight"])
    e0 = np.shape(params["estimator.encoder.0.weight"])
    if len(a0) != 2 or len(e0) != 2:
        raise ShapeError(
            f"actor.0.weight {a0} and estimator.encoder.0.weight {e0} must both be 2-D")
    obs_dim = a0[1] - VEL_DIM - LATENT_DIM
    if obs_dim <= 0:
        raise ShapeError(
            f"actor.0.weight has {a0[1]} in-features; expected N + 3 + 16 with N > 0")
    if e0[1] % obs_dim != 0:
        raise ShapeError(
            f"estimator.encoder.0.weight has {e0[1]} in-features, which is not a multiple of "
            f"N = {obs_dim} (from actor.0.weight in-features {a0[1]} = N + 3 + 16)")
    history_len = e0[1] // obs_dim
    # the actor's hidden widths: the out-features of its first three layers (any positive size)
    actor_hidden = []
    for layer in ACTOR_LAYERS[:-1]:
        shape = np.shape(params[f"{layer}.weight"])
        if len(shape) != 2 or shape[0] <= 0:
            raise ShapeError(f"{layer}.weight is {tuple(shape)}, expected a 2-D [out, in] matrix")
        actor_hidden.append(int(shape[0]))
    want = expected_shapes(obs_dim, history_len, tuple(actor_hidden))
    bad = [f"{k} is {tuple(np.shape(params[k]))}, expected {v}"
           for k, v in want.items() if tuple(np.shape(params[k])) != v]
    if bad:
        raise ShapeError(
            f"inconsistent shapes for N = {obs_dim}, H = {history_len}: " + "; ".join(bad))
    return obs_dim, history_len


def variant_for(obs_dim: int) -> str:
    for name, n in VARIANT_OBS_DIM.items():
        if n == obs_dim:
            return name
    raise ShapeError(f"one-step observation size N = {obs_dim} is neither 46 (himha) nor 45 (himloco)")


def default_metadata(obs_dim: int, history_len: int) -> dict:
    """The metadata record of the policy contract, in its canonical field order."""
    return {
        "contract_version": CONTRACT_VERSION,
        "variant": variant_for(obs_dim),
        "obs_dim": obs_dim,
        "history_len": history_len,
        "history_order": "newest_first",
        "joint_names": list(POLICY_JOINT_NAMES),
        "default_joint_pos_rad": list(DEFAULT_JOINT_POS_RAD),
        "action_scale": 0.5,
        "kp": 40.0,
        "kd": 2.0,
        "policy_rate_hz": 50.0,
        "obs_scales": {"command": [2.0, 2.0, 0.25], "ang_vel": 0.25, "dof_pos": 1.0, "dof_vel": 0.05},
        "clip_obs": 100.0,
        "clip_actions": 100.0,
        "est_vel_scale": 2.0,
    }


def metadata_json(metadata: Mapping) -> str:
    """Serialise metadata deterministically (field order kept, no extra whitespace variance)."""
    return json.dumps(metadata, separators=(", ", ": "), allow_nan=False)


# ----------------------------------------------------------------------------- numpy forward

def _elu(x: np.ndarray) -> np.ndarray:
    # ELU with alpha = 1; expm1 only on the non-positive part to avoid overflow warnings.
    return np.where(x > 0.0, x, np.expm1(np.minimum(x, 0.0)))


def _linear(params: Mapping[str, np.ndarray], layer: str, x: np.ndarray) -> np.ndarray:
    w = np.asarray(params[f"{layer}.weight"], dtype=np.float64)
    b = np.asarray(params[f"{layer}.bias"], dtype=np.float64)
    # Row-wise multiply-and-sum instead of BLAS: numpy's pairwise summation does not depend on
    # the CPU's BLAS kernel, so the float64 reference is reproducible bit for bit.
    return np.sum(w * x[None, :], axis=1) + b


def forward(params: Mapping[str, np.ndarray], obs_history) -> tuple[np.ndarray, np.ndarray]:
    """Reference forward pass in float64.

    obs_history: H*N values (shape [H*N] or [1, H*N]), newest step first.
    Returns (actions[12], est_vel[3]); est_vel is the raw network value (m/s times 2.0).
    """
    obs_dim, history_len = infer_dims(params)
    x = np.asarray(obs_history, dtype=np.float64).reshape(-1)
    if x.size != obs_dim * history_len:
        raise ValueError(f"obs_history has {x.size} values, the network takes "
                         f"{history_len} x {obs_dim} = {history_len * obs_dim}")
    h = x
    for i, layer in enumerate(ENCODER_LAYERS):
        h = _linear(params, layer, h)
        if i < len(ENCODER_LAYERS) - 1:
            h = _elu(h)
    vel = h[:VEL_DIM]
    z = h[VEL_DIM:ENCODER_OUT]
    z = z / max(float(np.sqrt(np.sum(z * z))), NORM_EPS)
    a = np.concatenate([x[:obs_dim], vel, z])
    for i, layer in enumerate(ACTOR_LAYERS):
        a = _linear(params, layer, a)
        if i < len(ACTOR_LAYERS) - 1:
            a = _elu(a)
    return a, vel.copy()


# ----------------------------------------------------------------------------- ONNX builder

def build_onnx(params: Mapping[str, np.ndarray], metadata: Mapping | None, N: int, H: int,
               *, check_shapes: bool = True):
    """Build the ONNX model (opset 17, float32) computing (actions, est_vel) from obs_history.

    metadata: the contract record stored as JSON under the single key ``himha.metadata``;
    None writes no metadata_props at all. The network shapes must agree with N and H (and with
    metadata's obs_dim/history_len when present) unless check_shapes is False, which exists only
    to produce deliberately broken test models.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    if check_shapes:
        n, h = infer_dims(params)
        if (n, h) != (N, H):
            raise ShapeError(f"parameters are for N = {n}, H = {h} but N = {N}, H = {H} was asked for")
        if metadata is not None:
            mn, mh = metadata.get("obs_dim"), metadata.get("history_len")
            if (mn, mh) != (N, H):
                raise ShapeError(f"metadata says obs_dim = {mn}, history_len = {mh} "
                                 f"but the network has N = {N}, H = {H}")
    input_dim = int(np.shape(params["estimator.encoder.0.weight"])[1])

    initializers = []
    for name in param_names():
        arr = np.ascontiguousarray(np.asarray(params[name], dtype=np.float32))
        initializers.append(numpy_helper.from_array(arr, name=name))

    def const_i64(name, values):
        initializers.append(numpy_helper.from_array(np.asarray(values, dtype=np.int64), name=name))
        return name

    def const_f32(name, values):
        initializers.append(numpy_helper.from_array(np.asarray(values, dtype=np.float32), name=name))
        return name

    nodes = []

    def gemm(x, layer, out):
        # Y = X * W^T + b with W in torch layout [out, in]
        nodes.append(helper.make_node("Gemm", [x, f"{layer}.weight", f"{layer}.bias"], [out],
                                      name=f"{layer}.gemm", alpha=1.0, beta=1.0, transB=1))
        return out

    def elu(x, out):
        nodes.append(helper.make_node("Elu", [x], [out], name=f"{out}.node", alpha=1.0))
        return out

    def slice_(x, start, end, out):
        s = const_i64(f"{out}.starts", [start])
        e = const_i64(f"{out}.ends", [end])
        a = const_i64(f"{out}.axes", [1])
        nodes.append(helper.make_node("Slice", [x, s, e, a], [out], name=f"{out}.slice"))
        return out

    # encoder
    h = INPUT_NAME
    for i, layer in enumerate(ENCODER_LAYERS):
        h = gemm(h, layer, f"encoder.{i}.linear")
        if i < len(ENCODER_LAYERS) - 1:
            h = elu(h, f"encoder.{i}.elu")
    vel = slice_(h, 0, VEL_DIM, "encoder.vel")
    z_raw = slice_(h, VEL_DIM, ENCODER_OUT, "encoder.z_raw")
    nodes.append(helper.make_node("ReduceL2", [z_raw], ["encoder.z_norm"], name="encoder.z_norm.node",
                                  axes=[1], keepdims=1))
    eps = const_f32("encoder.z_eps", NORM_EPS)
    nodes.append(helper.make_node("Max", ["encoder.z_norm", eps], ["encoder.z_denom"],
                                  name="encoder.z_denom.node"))
    nodes.append(helper.make_node("Div", [z_raw, "encoder.z_denom"], ["encoder.z"], name="encoder.z.node"))
    nodes.append(helper.make_node("Identity", [vel], [OUTPUT_EST_VEL], name="est_vel.node"))

    # actor
    current = slice_(INPUT_NAME, 0, N, "actor.current_obs")
    nodes.append(helper.make_node("Concat", [current, vel, "encoder.z"], ["actor.input"],
                                  name="actor.input.concat", axis=1))
    a = "actor.input"
    for i, layer in enumerate(ACTOR_LAYERS):
        last = i == len(ACTOR_LAYERS) - 1
        a = gemm(a, layer, OUTPUT_ACTIONS if last else f"actor.{i}.linear")
        if not last:
            a = elu(a, f"actor.{i}.elu")

    graph = helper.make_graph(
        nodes,
        "himha_policy",
        inputs=[helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, [1, input_dim])],
        outputs=[
            helper.make_tensor_value_info(OUTPUT_ACTIONS, TensorProto.FLOAT, [1, NUM_ACTIONS]),
            helper.make_tensor_value_info(OUTPUT_EST_VEL, TensorProto.FLOAT, [1, VEL_DIM]),
        ],
        initializer=initializers,
    )
    model = helper.make_model(graph, producer_name=PRODUCER_NAME,
                              opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    model.producer_version = str(CONTRACT_VERSION)
    model.doc_string = "HIM-HA locomotion policy (HIMLoco estimator + actor), newest-first history"
    if metadata is not None:
        helper.set_model_props(model, {METADATA_KEY: metadata_json(metadata)})
    onnx.checker.check_model(model, full_check=True)
    return model


def read_metadata(model) -> dict | None:
    """The parsed ``himha.metadata`` record of an onnx.ModelProto, or None if it has none."""
    for prop in model.metadata_props:
        if prop.key == METADATA_KEY:
            return json.loads(prop.value)
    return None


def model_bytes(model) -> bytes:
    """Deterministic serialisation of a ModelProto."""
    return model.SerializeToString(deterministic=True)


def run_onnxruntime(model_or_path, obs_history) -> tuple[np.ndarray, np.ndarray]:
    """Run a model under onnxruntime (CPU, one thread); returns (actions[12], est_vel[3])."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    src = model_bytes(model_or_path) if hasattr(model_or_path, "SerializeToString") else str(model_or_path)
    sess = ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])
    x = np.asarray(obs_history, dtype=np.float32).reshape(1, -1)
    actions, est_vel = sess.run([OUTPUT_ACTIONS, OUTPUT_EST_VEL], {INPUT_NAME: x})
    return actions.reshape(-1), est_vel.reshape(-1)
