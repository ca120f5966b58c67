"""Generate the random-weight test policies, their golden vectors and the broken test models.

    python3 tools/make_test_policy.py                    # everything (default)
    python3 tools/make_test_policy.py --variant himha    # policies/himha_test.onnx + golden
    python3 tools/make_test_policy.py --variant himloco  # tests/fixtures/himloco_test.onnx + golden
    python3 tools/make_test_policy.py --variant broken   # the deliberately broken fixtures
    python3 tools/make_test_policy.py --check            # verify committed files, write nothing

The weights are random (seeded), NOT a trained policy: the network will not walk. It exists to
test the inference pipeline end to end. Output is byte-for-byte deterministic.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import himha_net  # noqa: E402
import obs_reference  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
HISTORY_LEN = 6
SEEDS = {"himha": 46, "himloco": 45}
MODEL_PATHS = {"himha": "policies/himha_test.onnx", "himloco": "tests/fixtures/himloco_test.onnx"}
GOLDEN_PATHS = {"himha": "tests/fixtures/himha_test_golden.json",
                "himloco": "tests/fixtures/himloco_test_golden.json"}
BROKEN = ("bad_input_size", "missing_est_vel", "wrong_joint_order", "no_metadata", "nan_when_docking")
# Joint names in Unitree SDK order: what a wrongly exported model might declare.
SDK_JOINT_NAMES = [
    "FR_hip", "FR_thigh", "FR_calf",
    "FL_hip", "FL_thigh", "FL_calf",
    "RR_hip", "RR_thigh", "RR_calf",
    "RL_hip", "RL_thigh", "RL_calf",
]
# Largest |onnxruntime float32 - numpy float64| accepted for a golden case (consumers use 1e-5).
GOLDEN_MARGIN = 2e-6
# Factor applied to the +-100 "large" golden cases to keep float32 inference within GOLDEN_MARGIN.
LARGE_SCALE = 0.03


def make_params(obs_dim: int, history_len: int, seed: int) -> dict[str, np.ndarray]:
    """Random weights scaled like a trained network: W ~ N(0, 1/fan_in), b ~ N(0, 0.05^2)."""
    rng = np.random.Generator(np.random.PCG64(seed))
    shapes = himha_net.expected_shapes(obs_dim, history_len)
    params = {}
    for name in himha_net.param_names():
        shape = shapes[name]
        if name.endswith(".weight"):
            arr = rng.standard_normal(shape) / np.sqrt(shape[1])
        else:
            arr = 0.05 * rng.standard_normal(shape)
        params[name] = arr.astype(np.float32)
    return params


def _f32(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32).astype(np.float64)


def realistic_history(obs_dim: int, history_len: int, seed: int, docking: int,
                      start: str = "zeros", clip_age: int | None = None) -> np.ndarray:
    """A newest-first history built by the reference observation builder from plausible states.

    clip_age: if given, the step that many steps before the current one had a joint velocity
    far beyond the clip limit (so one entry of exactly 100 sits in that slot).
    """
    rng = np.random.Generator(np.random.PCG64(seed))
    default_sdk = np.asarray(obs_reference.DEFAULT_JOINT_POS_POLICY)[obs_reference.SDK_TO_POLICY]
    hist = obs_reference.History(obs_dim, history_len, start)
    last_action = np.zeros(12)
    cmd = (0.3, 0.0, 0.05) if docking else (0.9, -0.2, 0.4)
    buf = None
    steps = history_len + 2
    for t in range(steps):
        roll, pitch, yaw = rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(-3, 3)
        quat = obs_reference._quat_from_rpy(roll, pitch, yaw)
        dq = rng.normal(0.0, 5.0, 12)
        if clip_age is not None and t == steps - 1 - clip_age:
            dq[11] = 3000.0  # RL_calf (SDK index 11): 150 after scaling, clipped to 100
        obs = obs_reference.one_step_obs(quat, rng.normal(0.0, 0.5, 3),
                                         default_sdk + rng.normal(0.0, 0.2, 12), dq, cmd, docking,
                                         last_action, obs_dim)
        buf = hist.push(obs)
        last_action = rng.normal(0.0, 0.8, 12)
    return buf


def golden_inputs(obs_dim: int, history_len: int, seed: int) -> list[tuple[str, np.ndarray]]:
    rng = np.random.Generator(np.random.PCG64(seed + 1000))
    size = obs_dim * history_len
    cases = [
        ("all_zeros", np.zeros(size)),
        ("small_random", rng.normal(0.0, 0.1, size)),
        ("uniform_unit", rng.uniform(-1.0, 1.0, size)),
        ("realistic_walking", realistic_history(obs_dim, history_len, seed + 1, docking=0)),
        ("realistic_docking", realistic_history(obs_dim, history_len, seed + 2, docking=1)),
        ("realistic_first_fill", realistic_history(obs_dim, history_len, seed + 3, docking=0,
                                                   start="first")),
        ("realistic_clipped_entries_in_history", realistic_history(obs_dim, history_len, seed + 4,
                                                                   docking=0, clip_age=3)),
        ("only_current_step", np.concatenate([rng.normal(0.0, 1.0, obs_dim),
                                              np.zeros(size - obs_dim)])),
        # Large inputs, scaled down from the +-100 clip range: with every entry near +-100 the
        # outputs reach ~50 and float32 inference differs from the exact value by ~3e-5.
        ("large_uniform_scaled", LARGE_SCALE * rng.uniform(-100.0, 100.0, size)),
        ("large_constant_plus", np.full(size, 100.0 * LARGE_SCALE)),
        ("large_constant_minus", np.full(size, -100.0 * LARGE_SCALE)),
        ("large_alternating_sign", 100.0 * LARGE_SCALE * (-1.0) ** np.arange(size)),
    ]
    return [(name, _f32(x)) for name, x in cases]


def build_variant(variant: str):
    """Returns (model, golden dict, max |ort - numpy|) for the himha or himloco test network."""
    obs_dim = himha_net.VARIANT_OBS_DIM[variant]
    params = make_params(obs_dim, HISTORY_LEN, SEEDS[variant])
    model = himha_net.build_onnx(params, himha_net.default_metadata(obs_dim, HISTORY_LEN),
                                 obs_dim, HISTORY_LEN)
    cases = []
    worst = 0.0
    for name, x in golden_inputs(obs_dim, HISTORY_LEN, SEEDS[variant]):
        actions, est_vel = himha_net.forward(params, x)
        ort_a, ort_v = himha_net.run_onnxruntime(model, x)
        diff = max(float(np.max(np.abs(ort_a - actions))), float(np.max(np.abs(ort_v - est_vel))))
        if diff > GOLDEN_MARGIN:
            raise RuntimeError(f"{variant} case {name}: onnxruntime differs from numpy by {diff:.3g} "
                               f"(> {GOLDEN_MARGIN}); scale this case down")
        worst = max(worst, diff)
        cases.append({"name": name,
                      "obs_history": [float(v) for v in x],
                      "actions": [float(v) for v in actions],
                      "est_vel": [float(v) for v in est_vel]})
    golden = {
        "model": MODEL_PATHS[variant],
        "variant": variant,
        "obs_dim": obs_dim,
        "history_len": HISTORY_LEN,
        "seed": SEEDS[variant],
        "note": "outputs are the float64 numpy reference of the raw network (actions unclipped, "
                "est_vel in units of lin_vel scale 2.0); obs_history values are float32-exact",
        "cases": cases,
    }
    return model, golden, worst


def build_broken() -> dict[str, object]:
    """The deliberately broken models, all derived from the himha test weights."""
    import onnx

    obs_dim = himha_net.VARIANT_OBS_DIM["himha"]
    params = make_params(obs_dim, HISTORY_LEN, SEEDS["himha"])
    meta = himha_net.default_metadata(obs_dim, HISTORY_LEN)
    out = {}

    # input [1, 275]: the encoder takes 275 inputs, metadata still says 46 x 6
    short = dict(params)
    short["estimator.encoder.0.weight"] = np.ascontiguousarray(params["estimator.encoder.0.weight"][:, :275])
    out["bad_input_size"] = himha_net.build_onnx(short, meta, obs_dim, HISTORY_LEN, check_shapes=False)

    # no est_vel output
    m = himha_net.build_onnx(params, meta, obs_dim, HISTORY_LEN)
    keep = [o for o in m.graph.output if o.name != himha_net.OUTPUT_EST_VEL]
    del m.graph.output[:]
    m.graph.output.extend(keep)
    nodes = [n for n in m.graph.node if himha_net.OUTPUT_EST_VEL not in n.output]
    del m.graph.node[:]
    m.graph.node.extend(nodes)
    onnx.checker.check_model(m, full_check=True)
    out["missing_est_vel"] = m

    # metadata declares the SDK joint order
    wrong = dict(meta)
    wrong["joint_names"] = list(SDK_JOINT_NAMES)
    out["wrong_joint_order"] = himha_net.build_onnx(params, wrong, obs_dim, HISTORY_LEN)

    # a valid network without any metadata_props
    out["no_metadata"] = himha_net.build_onnx(params, None, obs_dim, HISTORY_LEN)

    # the test network, but its actions turn NaN while D (input 45) is 1: sqrt(-D) is 0 or NaN
    from onnx import helper

    m = himha_net.build_onnx(params, meta, obs_dim, HISTORY_LEN)
    for node in m.graph.node:
        node.output[:] = ["actions_raw" if o == himha_net.OUTPUT_ACTIONS else o for o in node.output]
    m.graph.initializer.extend([
        onnx.numpy_helper.from_array(np.array([45], dtype=np.int64), "nan_d_start"),
        onnx.numpy_helper.from_array(np.array([46], dtype=np.int64), "nan_d_end"),
        onnx.numpy_helper.from_array(np.array([1], dtype=np.int64), "nan_d_axis"),
    ])
    m.graph.node.extend([
        helper.make_node("Slice", [himha_net.INPUT_NAME, "nan_d_start", "nan_d_end", "nan_d_axis"], ["nan_d"]),
        helper.make_node("Neg", ["nan_d"], ["nan_neg_d"]),
        helper.make_node("Sqrt", ["nan_neg_d"], ["nan_sqrt"]),
        helper.make_node("Add", ["actions_raw", "nan_sqrt"], [himha_net.OUTPUT_ACTIONS]),
    ])
    onnx.checker.check_model(m, full_check=True)
    out["nan_when_docking"] = m
    return out


def all_outputs(variants) -> dict[str, bytes]:
    """Relative path -> file content for the requested variants ("himha", "himloco", "broken")."""
    files: dict[str, bytes] = {}
    for v in variants:
        if v == "broken":
            for name, model in build_broken().items():
                files[f"tests/fixtures/{name}.onnx"] = himha_net.model_bytes(model)
            continue
        model, golden, worst = build_variant(v)
        files[MODEL_PATHS[v]] = himha_net.model_bytes(model)
        files[GOLDEN_PATHS[v]] = obs_reference.dumps_fixture(golden).encode()
        print(f"{v}: {len(golden['cases'])} golden cases, max |onnxruntime - numpy| = {worst:.3g}")
    return files


def same_content(rel_path: str, committed: bytes, regenerated: bytes) -> bool:
    """ONNX files must match byte for byte; golden JSON values to 1e-12 relative (last-ulp
    differences of libm between machines are not a change)."""
    if committed == regenerated:
        return True
    if rel_path.endswith(".json"):
        return obs_reference.json_close(json.loads(committed), json.loads(regenerated))
    return False


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Generate the random-weight HIM-HA test policies.")
    ap.add_argument("--variant", choices=["all", "himha", "himloco", "broken"], default="all")
    ap.add_argument("--root", type=Path, default=REPO_ROOT, help="repository root to write into")
    ap.add_argument("--check", action="store_true",
                    help="write nothing; exit 1 if any committed file differs from a regeneration")
    args = ap.parse_args(argv)
    variants = ["himha", "himloco", "broken"] if args.variant == "all" else [args.variant]
    files = all_outputs(variants)
    status = 0
    for rel, data in files.items():
        path = args.root / rel
        if args.check:
            same = path.exists() and same_content(rel, path.read_bytes(), data)
            print(f"{rel}: {'up to date' if same else 'DIFFERS'}")
            status |= 0 if same else 1
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
            print(f"wrote {rel} ({len(data)} bytes)")
    return status


if __name__ == "__main__":
    sys.exit(main())
