"""Write torch-format checkpoints WITHOUT torch (for testing the exporter on realistic files).

The file layout is the torch >= 1.6 zip format that torch.save produces:

    <name>/data.pkl                  pickle protocol 2; tensors are
                                     torch._utils._rebuild_tensor_v2(storage, offset, size, stride,
                                                                     requires_grad, OrderedDict())
                                     storages are persistent ids
                                     ('storage', torch.FloatStorage, key, 'cpu', numel)
    <name>/byteorder                 "little"
    <name>/data/<key>                raw little-endian storage bytes
    <name>/version                   "3"
    <name>/.data/serialization_id    an id string

`make_himloco_checkpoint` builds the dict that HIMLoco's runner saves: model_state_dict (with std,
estimator.encoder/target/proto, actor and critic weights, and the _metadata attribute a torch
state dict carries), optimizer_state_dict and estimator_optimizer_state_dict (Adam), iter, infos.
"""

from __future__ import annotations

import collections
import io
import pickle
import zipfile
from pathlib import Path

import numpy as np

STORAGE_NAMES = {
    np.dtype("float32"): "FloatStorage",
    np.dtype("float64"): "DoubleStorage",
    np.dtype("float16"): "HalfStorage",
    np.dtype("int64"): "LongStorage",
    np.dtype("int32"): "IntStorage",
    np.dtype("int16"): "ShortStorage",
    np.dtype("int8"): "CharStorage",
    np.dtype("uint8"): "ByteStorage",
    np.dtype("bool"): "BoolStorage",
}


class TorchGlobal:
    """A reference to a torch name, pickled as a GLOBAL opcode (torch need not be importable)."""

    _cache: dict = {}

    def __new__(cls, module: str, name: str):
        key = (module, name)
        if key not in cls._cache:
            obj = super().__new__(cls)
            obj.module, obj.name = module, name
            cls._cache[key] = obj
        return cls._cache[key]

    def __call__(self, *args):  # pickle requires reduce functions to be callable
        raise RuntimeError(f"{self.module}.{self.name} is only a pickling placeholder")

    def __reduce__(self):
        raise TypeError("TorchGlobal is written by the checkpoint pickler only")


REBUILD_TENSOR = TorchGlobal("torch._utils", "_rebuild_tensor_v2")


class StorageRef:
    """A flat storage (1-D numpy array). Tensors sharing one StorageRef share the storage."""

    def __init__(self, data):
        self.data = np.ascontiguousarray(np.asarray(data).reshape(-1))
        if self.data.dtype not in STORAGE_NAMES:
            raise TypeError(f"no torch storage for dtype {self.data.dtype}")


class TensorRef:
    """A tensor view: storage, element offset, size and stride (in elements), like torch."""

    def __init__(self, storage: StorageRef, offset: int, size, stride, requires_grad: bool = False):
        self.storage = storage
        self.offset = int(offset)
        self.size = tuple(int(s) for s in size)
        self.stride = tuple(int(s) for s in stride)
        self.requires_grad = requires_grad

    @classmethod
    def contiguous(cls, array) -> "TensorRef":
        a = np.asarray(array, order="C")  # (np.ascontiguousarray would make 0-d arrays 1-d)
        stride = []
        acc = 1
        for n in reversed(a.shape):
            stride.append(acc)
            acc *= n
        return cls(StorageRef(a), 0, a.shape, tuple(reversed(stride)))

    def to_numpy(self) -> np.ndarray:
        """What a correct reader must produce."""
        flat = self.storage.data
        if not self.size:
            return flat[self.offset].copy()
        idx = np.full(self.size, self.offset, dtype=np.int64)
        for axis, st in enumerate(self.stride):
            shape = [1] * len(self.size)
            shape[axis] = self.size[axis]
            idx = idx + (np.arange(self.size[axis]) * st).reshape(shape)
        return flat[idx]


def strided_view(array, offset: int = 0, pad: int = 0) -> TensorRef:
    """A TensorRef equal to `array` (2-D) but stored transposed (column-major, non-contiguous
    strides) inside a larger storage starting at element `offset`, with `pad` junk elements after."""
    a = np.asarray(array)
    if a.ndim != 2:
        raise ValueError("strided_view takes a 2-D array")
    rows, cols = a.shape
    junk_head = np.full(offset, 1e30, dtype=a.dtype)
    junk_tail = np.full(pad, -1e30, dtype=a.dtype)
    flat = np.concatenate([junk_head, a.T.reshape(-1), junk_tail])
    return TensorRef(StorageRef(flat), offset, (rows, cols), (1, rows))


class _CheckpointPickler(pickle._Pickler):  # the pure-Python pickler lets us emit raw GLOBALs
    dispatch = dict(pickle._Pickler.dispatch)

    def __init__(self, file):
        super().__init__(file, protocol=2)
        self.storages: dict[int, tuple[str, StorageRef]] = {}

    def persistent_id(self, obj):
        if isinstance(obj, StorageRef):
            if id(obj) not in self.storages:
                self.storages[id(obj)] = (str(len(self.storages)), obj)
            key, _ = self.storages[id(obj)]
            stype = TorchGlobal("torch", STORAGE_NAMES[obj.data.dtype])
            return ("storage", stype, key, "cpu", int(obj.data.size))
        return None

    def reducer_override(self, obj):
        if isinstance(obj, np.ndarray):
            obj = TensorRef.contiguous(obj)
        if isinstance(obj, TensorRef):
            return (REBUILD_TENSOR, (obj.storage, obj.offset, obj.size, obj.stride,
                                     obj.requires_grad, collections.OrderedDict()))
        return NotImplemented

    def save_torch_global(self, obj):
        self.write(pickle.GLOBAL + obj.module.encode() + b"\n" + obj.name.encode() + b"\n")
        self.memoize(obj)

    dispatch[TorchGlobal] = save_torch_global


def write_checkpoint(path, obj, archive_name: str | None = None) -> Path:
    """Write obj (dicts/lists/tuples/scalars, numpy arrays and TensorRefs) as a torch checkpoint."""
    path = Path(path)
    name = archive_name or path.stem
    buf = io.BytesIO()
    pickler = _CheckpointPickler(buf)
    pickler.dump(obj)

    def info(entry):
        zi = zipfile.ZipInfo(f"{name}/{entry}", date_time=(1980, 1, 1, 0, 0, 0))
        zi.compress_type = zipfile.ZIP_STORED
        return zi

    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr(info("data.pkl"), buf.getvalue())
        zf.writestr(info("byteorder"), b"little")
        for key, storage in pickler.storages.values():
            zf.writestr(info(f"data/{key}"), storage.data.astype(storage.data.dtype.newbyteorder("<")).tobytes())
        zf.writestr(info("version"), b"3\n")
        zf.writestr(info(".data/serialization_id"), b"1234567890123456789012345678901234567890")
    return path


def write_raw_checkpoint(path, pickle_bytes: bytes, storages: dict[str, bytes] | None = None,
                         archive_name: str = "archive") -> Path:
    """Write an arbitrary data.pkl into the zip layout (for testing refusals)."""
    path = Path(path)
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr(f"{archive_name}/data.pkl", pickle_bytes)
        zf.writestr(f"{archive_name}/byteorder", b"little")
        for key, raw in (storages or {}).items():
            zf.writestr(f"{archive_name}/data/{key}", raw)
        zf.writestr(f"{archive_name}/version", b"3\n")
    return path


# ----------------------------------------------------------------------------- HIMLoco layout

def _linear_layers(prefix, dims, rng, sd):
    for i in range(len(dims) - 1):
        sd[f"{prefix}.{2 * i}.weight"] = (rng.standard_normal((dims[i + 1], dims[i]))
                                          / np.sqrt(dims[i])).astype(np.float32)
        sd[f"{prefix}.{2 * i}.bias"] = (0.05 * rng.standard_normal(dims[i + 1])).astype(np.float32)


def _module_metadata(keys) -> collections.OrderedDict:
    """The _metadata attribute torch attaches to a state dict: {module path: {'version': 1}}."""
    md = collections.OrderedDict()
    md[""] = {"version": 1}
    for k in keys:
        parts = k.split(".")[:-1]
        for i in range(1, len(parts) + 1):
            md.setdefault(".".join(parts[:i]), {"version": 1})
    return md


def _adam_state(params: list, step: float) -> dict:
    state = {}
    for i, p in enumerate(params):
        shape = p.size if isinstance(p, TensorRef) else np.shape(p)
        state[i] = {"step": np.asarray(step, dtype=np.float32),
                    "exp_avg": np.full(shape, 1e-3, dtype=np.float32),
                    "exp_avg_sq": np.full(shape, 1e-6, dtype=np.float32)}
    group = {"lr": 1e-3, "betas": (0.9, 0.999), "eps": 1e-08, "weight_decay": 0, "amsgrad": False,
             "maximize": False, "foreach": None, "capturable": False, "differentiable": False,
             "fused": None, "params": list(range(len(params)))}
    return {"state": state, "param_groups": [group]}


def make_himloco_state_dict(obs_dim: int = 46, history_len: int = 6, seed: int = 7,
                            num_privileged_obs: int | None = None) -> collections.OrderedDict:
    """A HIMActorCritic state dict in torch's key order: std, estimator.*, actor.*, critic.*."""
    rng = np.random.Generator(np.random.PCG64(seed))
    if num_privileged_obs is None:
        num_privileged_obs = obs_dim + 3 + 3 + 187  # + lin vel, disturbance, height samples
    sd = collections.OrderedDict()
    sd["std"] = np.ones(12, dtype=np.float32)
    _linear_layers("estimator.encoder", [history_len * obs_dim, 128, 64, 19], rng, sd)
    _linear_layers("estimator.target", [obs_dim, 128, 64, 16], rng, sd)
    proto = rng.standard_normal((32, 16))
    sd["estimator.proto.weight"] = (proto / np.linalg.norm(proto, axis=1, keepdims=True)).astype(np.float32)
    _linear_layers("actor", [obs_dim + 19, 512, 256, 128, 12], rng, sd)
    _linear_layers("critic", [num_privileged_obs, 512, 256, 128, 1], rng, sd)
    sd._metadata = _module_metadata(sd.keys())
    return sd


def make_himloco_checkpoint(state_dict, iteration: int = 1500) -> dict:
    """The dict HIMOnPolicyRunner.save writes, with optimizer states for realism."""
    params = [v for v in state_dict.values()]
    est = [v for k, v in state_dict.items() if k.startswith("estimator.")]
    return {
        "model_state_dict": state_dict,
        "optimizer_state_dict": _adam_state(params, float(iteration * 5)),
        "estimator_optimizer_state_dict": _adam_state(est, float(iteration * 5)),
        "iter": iteration,
        "infos": None,
    }


def state_dict_arrays(state_dict) -> dict[str, np.ndarray]:
    """The numpy values a correct reader must return for each entry of a state dict."""
    return {k: (v.to_numpy() if isinstance(v, TensorRef) else np.asarray(v)) for k, v in state_dict.items()}
