"""Convert a HIMLoco / HIM-HA training checkpoint (model_<iter>.pt) into the himha ONNX policy.

    python3 tools/export_onnx.py model_1500.pt --out policy.onnx [--variant auto|himha|himloco]
                                 [--history-len 6]

PyTorch is not needed. A torch checkpoint (torch >= 1.6 zip format) is a zip archive:

    <name>/data.pkl       pickle (protocol 2) of the saved object
    <name>/data/<key>     raw storage bytes, one entry per storage
    <name>/byteorder      "little" or "big" (absent in old files: little)
    <name>/version        format version

The pickle refers to storages by persistent id ('storage', <torch.XStorage>, key, location, numel)
and rebuilds tensors with torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...).
It is read with a restricted unpickler that resolves only those few torch names and
collections.OrderedDict; any other global is refused, so loading never runs code from the file.

N (one-step observation size) and H (history length) come from the shapes:
actor.0.weight in-features = N + 3 + 16, estimator.encoder.0.weight in-features = H * N.
"""

from __future__ import annotations

import argparse
import collections
import io
import pickle
import sys
import zipfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import himha_net  # noqa: E402


class CheckpointError(Exception):
    """The file is not a checkpoint this exporter can read safely."""


# storage class name -> numpy dtype code (without byte order); bfloat16 handled separately
STORAGE_DTYPES = {
    "FloatStorage": "f4",
    "DoubleStorage": "f8",
    "HalfStorage": "f2",
    "BFloat16Storage": "bf16",
    "LongStorage": "i8",
    "IntStorage": "i4",
    "ShortStorage": "i2",
    "CharStorage": "i1",
    "ByteStorage": "u1",
    "BoolStorage": "b1",
}


class StorageType:
    """Stands in for torch.<X>Storage: only carries the element type."""

    __slots__ = ("name",)

    def __init__(self, name: str):
        self.name = name

    def __repr__(self):
        return f"torch.{self.name}"


class Storage:
    """A loaded storage: a flat numpy array of its elements."""

    __slots__ = ("key", "array")

    def __init__(self, key: str, array: np.ndarray):
        self.key = key
        self.array = array


def _decode_storage(raw: bytes, type_name: str, big_endian: bool) -> np.ndarray:
    code = STORAGE_DTYPES[type_name]
    order = ">" if big_endian else "<"
    if code == "bf16":
        if len(raw) % 2:
            raise CheckpointError("bfloat16 storage has an odd number of bytes")
        bits = np.frombuffer(raw, dtype=order + "u2").astype(np.uint32) << 16
        return bits.view(np.float32)
    if code == "b1":
        return np.frombuffer(raw, dtype=np.uint8).astype(bool)
    dtype = np.dtype(order + code) if code not in ("i1", "u1") else np.dtype(code)
    if len(raw) % dtype.itemsize:
        raise CheckpointError(f"storage of {type_name} has {len(raw)} bytes, "
                              f"not a multiple of {dtype.itemsize}")
    return np.frombuffer(raw, dtype=dtype).astype(dtype.newbyteorder("="))


def _as_int_tuple(value, what: str) -> tuple[int, ...]:
    if isinstance(value, int):
        value = (value,)
    if not isinstance(value, (tuple, list)) or not all(isinstance(v, int) for v in value):
        raise CheckpointError(f"tensor {what} must be a tuple of ints, got {value!r}")
    return tuple(value)


def rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False,
                      backward_hooks=None, metadata=None):
    """Replacement for torch._utils._rebuild_tensor_v2: returns a contiguous numpy copy."""
    if not isinstance(storage, Storage):
        raise CheckpointError(f"tensor rebuilt from {type(storage).__name__}, not a storage")
    if not isinstance(storage_offset, int) or storage_offset < 0:
        raise CheckpointError(f"bad storage offset {storage_offset!r}")
    size = _as_int_tuple(size, "size")
    stride = _as_int_tuple(stride, "stride")
    if len(size) != len(stride):
        raise CheckpointError(f"tensor size {size} and stride {stride} differ in rank")
    if any(s < 0 for s in size) or any(s < 0 for s in stride):
        raise CheckpointError(f"negative size or stride: size {size}, stride {stride}")
    flat = storage.array
    if any(s == 0 for s in size):
        return np.zeros(size, dtype=flat.dtype)
    last = storage_offset + sum((n - 1) * st for n, st in zip(size, stride))
    if last >= flat.size:
        raise CheckpointError(
            f"tensor (offset {storage_offset}, size {size}, stride {stride}) reaches element {last} "
            f"of storage {storage.key} which has only {flat.size}")
    view = np.lib.stride_tricks.as_strided(
        flat[storage_offset:], shape=size, strides=tuple(st * flat.itemsize for st in stride),
        writeable=False)
    return np.array(view, copy=True, order="C")


def rebuild_parameter(data, requires_grad=False, backward_hooks=None):
    """Replacement for torch._utils._rebuild_parameter (nn.Parameter wraps a tensor)."""
    if not isinstance(data, np.ndarray):
        raise CheckpointError(f"parameter rebuilt from {type(data).__name__}, not a tensor")
    return data


def rebuild_parameter_with_state(data, requires_grad=False, backward_hooks=None, state=None):
    return rebuild_parameter(data, requires_grad, backward_hooks)


ALLOWED_GLOBALS = {
    ("torch._utils", "_rebuild_tensor_v2"): rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): rebuild_parameter_with_state,
    ("collections", "OrderedDict"): collections.OrderedDict,
}


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler for torch checkpoints that resolves only the names a state dict needs."""

    def __init__(self, data: bytes, archive: zipfile.ZipFile, prefix: str, big_endian: bool):
        super().__init__(io.BytesIO(data))
        self._archive = archive
        self._prefix = prefix
        self._big_endian = big_endian
        self._storages: dict[str, Storage] = {}

    def find_class(self, module, name):
        if module == "torch" and name in STORAGE_DTYPES:
            return StorageType(name)
        fn = ALLOWED_GLOBALS.get((module, name))
        if fn is None:
            raise CheckpointError(
                f"refusing to load global {module}.{name}: the checkpoint may only reference "
                f"torch storages, torch._utils._rebuild_tensor_v2/_rebuild_parameter and "
                f"collections.OrderedDict (a state dict never needs more; loading arbitrary "
                f"pickles could run code)")
        return fn

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise CheckpointError(f"unsupported persistent id {pid!r} (expected a 'storage' record)")
        _, stype, key, _location, numel = pid
        if not isinstance(stype, StorageType):
            raise CheckpointError(f"storage record names {stype!r}, not a torch storage type")
        if not isinstance(key, str) or "/" in key or key.startswith("."):
            raise CheckpointError(f"bad storage key {key!r}")
        cached = self._storages.get(key)
        if cached is not None:
            return cached
        entry = f"{self._prefix}data/{key}"
        try:
            raw = self._archive.read(entry)
        except KeyError:
            raise CheckpointError(f"storage {key} missing from the archive (no entry {entry})") from None
        arr = _decode_storage(raw, stype.name, self._big_endian)
        if isinstance(numel, int) and numel not in (arr.size, len(raw)):
            raise CheckpointError(f"storage {key} should hold {numel} elements, the archive has {arr.size}")
        storage = Storage(key, arr)
        self._storages[key] = storage
        return storage


def load_checkpoint(path) -> object:
    """Load a torch zip checkpoint without torch. Tensors come back as numpy arrays."""
    path = Path(path)
    if not zipfile.is_zipfile(path):
        with open(path, "rb") as f:
            head = f.read(2)
        if head[:1] == b"\x80":
            raise CheckpointError(
                f"{path}: legacy (pre-zip) torch serialization is not supported; re-save it with "
                f"torch >= 1.6 (torch.save default) first")
        raise CheckpointError(f"{path}: not a torch checkpoint (not a zip archive)")
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        pkls = [n for n in names if n.endswith("data.pkl") and n.count("/") == 1]
        if any(n.endswith("/constants.pkl") for n in names) or any("/code/" in n for n in names):
            raise CheckpointError(
                f"{path}: this is a TorchScript module (e.g. HIMLoco's exported policy_1.pt), which "
                f"returns actions only; export from the training checkpoint model_<iter>.pt instead")
        if len(pkls) != 1:
            raise CheckpointError(f"{path}: expected exactly one <name>/data.pkl, found {pkls or 'none'}")
        prefix = pkls[0][: -len("data.pkl")]
        big_endian = False
        if f"{prefix}byteorder" in names:
            order = zf.read(f"{prefix}byteorder").decode("ascii", "replace").strip()
            if order not in ("little", "big"):
                raise CheckpointError(f"{path}: unknown byteorder {order!r}")
            big_endian = order == "big"
        unpickler = RestrictedUnpickler(zf.read(pkls[0]), zf, prefix, big_endian)
        try:
            return unpickler.load()
        except CheckpointError:
            raise
        except Exception as exc:  # malformed pickle
            raise CheckpointError(f"{path}: cannot read {pkls[0]}: {exc}") from exc


def extract_params(obj) -> dict[str, np.ndarray]:
    """The deployment parameters (actor + estimator encoder) from a loaded checkpoint as float32."""
    if isinstance(obj, dict) and "model_state_dict" in obj:
        state = obj["model_state_dict"]
    elif isinstance(obj, dict) and "actor.0.weight" in obj:
        state = obj  # a bare state dict
    else:
        keys = list(obj.keys())[:10] if isinstance(obj, dict) else type(obj).__name__
        raise CheckpointError(f"no model_state_dict in the checkpoint (top level: {keys})")
    if not isinstance(state, dict):
        raise CheckpointError(f"model_state_dict is a {type(state).__name__}, not a dict")
    missing = [k for k in himha_net.param_names() if k not in state]
    if missing:
        raise CheckpointError(f"model_state_dict lacks {', '.join(missing)} (is this a HIMLoco checkpoint?)")
    params = {}
    for k in himha_net.param_names():
        v = state[k]
        if not isinstance(v, np.ndarray) or v.dtype.kind != "f":
            raise CheckpointError(f"{k} is not a floating-point tensor")
        if not np.all(np.isfinite(v)):
            raise CheckpointError(f"{k} contains NaN or infinity")
        params[k] = v.astype(np.float32)
    return params


def export(checkpoint, out, variant: str = "auto", history_len: int | None = None,
           verify: bool = True):
    """Convert checkpoint -> ONNX at out. Returns (model, metadata). Raises CheckpointError."""
    params = extract_params(load_checkpoint(checkpoint))
    try:
        obs_dim, hist = himha_net.infer_dims(params)
    except himha_net.ShapeError as exc:
        raise CheckpointError(f"{checkpoint}: {exc}") from None
    if variant not in ("auto", "himha", "himloco"):
        raise CheckpointError(f"unknown variant {variant!r}")
    if obs_dim not in himha_net.VARIANT_OBS_DIM.values():
        raise CheckpointError(
            f"{checkpoint}: the network's one-step observation has N = {obs_dim} entries "
            f"(actor.0.weight in-features {obs_dim + 19} = N + 3 + 16); the contract knows only "
            f"46 (himha) and 45 (himloco)")
    found = himha_net.variant_for(obs_dim)
    if variant != "auto" and variant != found:
        raise CheckpointError(
            f"{checkpoint}: --variant {variant} needs N = {himha_net.VARIANT_OBS_DIM[variant]}, "
            f"but the network's shapes give N = {obs_dim} ({found})")
    if history_len is not None and history_len != hist:
        raise CheckpointError(
            f"{checkpoint}: --history-len {history_len} was asked for, but the network's shapes give "
            f"H = {hist} (estimator.encoder.0.weight in-features {hist * obs_dim} = H x N with N = {obs_dim})")
    metadata = himha_net.default_metadata(obs_dim, hist)
    model = himha_net.build_onnx(params, metadata, obs_dim, hist)
    if verify:
        _verify(model, params, obs_dim * hist)
    Path(out).write_bytes(himha_net.model_bytes(model))
    return model, metadata


def _verify(model, params, input_dim: int) -> None:
    """Check the ONNX model against the numpy forward pass (skipped without onnxruntime)."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        print("note: onnxruntime not installed, skipping the output check", file=sys.stderr)
        return
    rng = np.random.Generator(np.random.PCG64(0))
    for scale in (0.0, 0.3, 1.0):
        x = (scale * rng.standard_normal(input_dim)).astype(np.float32)
        a_ref, v_ref = himha_net.forward(params, x)
        a, v = himha_net.run_onnxruntime(model, x)
        err = max(float(np.max(np.abs(a - a_ref))), float(np.max(np.abs(v - v_ref))))
        bound = 1e-4 * max(1.0, float(np.max(np.abs(a_ref))), float(np.max(np.abs(v_ref))))
        if err > bound:
            raise CheckpointError(f"exported model differs from the reference forward pass by {err:.3g}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description="Convert a HIMLoco/HIM-HA checkpoint (model_<iter>.pt) to the himha ONNX policy.")
    ap.add_argument("checkpoint", type=Path, help="training checkpoint, e.g. model_1500.pt")
    ap.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    ap.add_argument("--variant", choices=["auto", "himha", "himloco"], default="auto",
                    help="expected variant: himha (N = 46, with D) or himloco (N = 45); "
                         "auto takes it from the shapes (default)")
    ap.add_argument("--history-len", type=int, default=None,
                    help="expected history length; refuse the checkpoint if its shapes disagree "
                         "(default: take it from the shapes)")
    ap.add_argument("--no-verify", action="store_true",
                    help="skip the onnxruntime-vs-numpy check of the written model")
    args = ap.parse_args(argv)
    try:
        _, meta = export(args.checkpoint, args.out, args.variant, args.history_len,
                         verify=not args.no_verify)
    except CheckpointError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: variant {meta['variant']}, N = {meta['obs_dim']}, "
          f"H = {meta['history_len']}, input [1, {meta['obs_dim'] * meta['history_len']}], "
          f"outputs actions [1, 12], est_vel [1, 3]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
