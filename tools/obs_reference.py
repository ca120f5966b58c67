"""Independent numpy reference of the HIM-HA observation builder, written from the policy contract.

One-step observation (policy joint order), N = 46 (HIM-HA) or 45 (HIMLoco, no D):

    [0:3]   command (vx, vy, yaw rate) * (2.0, 2.0, 0.25)
    [3:6]   gyroscope (body angular velocity, rad/s) * 0.25
    [6:9]   projected gravity g = R^T (0, 0, -1) from the quaternion (w, x, y, z)
    [9:21]  (q_policy - default_policy) * 1.0
    [21:33] dq_policy * 0.05
    [33:45] last action: the network output of the previous step, clipped to +-100 (zeros at t = 0)
    [45]    D, the docking signal (N = 46 only)

every entry clipped to +-100. The robot reports joints in SDK order (FR, FL, RR, RL); the policy
uses FL, FR, RL, RR: policy[i] = sdk[SDK_TO_POLICY[i]].

The network input is the last H = 6 one-step observations, NEWEST FIRST (current step at
indices 0..N-1), starting from zeros ("zeros") or from the first observation repeated ("first").

Run as a script to regenerate tests/fixtures/obs_sequence.json.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

SDK_TO_POLICY = [3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8]
DEFAULT_JOINT_POS_POLICY = [0.0, 0.8, -1.5] * 4
COMMAND_SCALE = [2.0, 2.0, 0.25]
ANG_VEL_SCALE = 0.25
DOF_POS_SCALE = 1.0
DOF_VEL_SCALE = 0.05
CLIP_OBS = 100.0
CLIP_ACTIONS = 100.0
HISTORY_LEN = 6
HISTORY_STARTS = ("zeros", "first")

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_FIXTURE = REPO_ROOT / "tests" / "fixtures" / "obs_sequence.json"
FIXTURE_SEED = 20240046


def projected_gravity(quat_wxyz) -> np.ndarray:
    """World gravity direction (0, 0, -1) expressed in the body frame, from a Unitree quaternion.

    Level -> (0, 0, -1); nose pitched down by theta (rotation +theta about body y) -> gx = +sin(theta).
    """
    w, x, y, z = (float(v) for v in quat_wxyz)
    return np.array([
        2.0 * (w * y - x * z),
        -2.0 * (w * x + y * z),
        1.0 - 2.0 * (w * w + z * z),
    ])


def rotation_matrix(quat_wxyz) -> np.ndarray:
    """Body-to-world rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in quat_wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def sdk_to_policy(values_sdk) -> np.ndarray:
    v = np.asarray(values_sdk, dtype=np.float64)
    if v.shape != (12,):
        raise ValueError(f"expected 12 joint values, got shape {v.shape}")
    return v[SDK_TO_POLICY]


def one_step_obs(quat_wxyz, gyro, q_sdk, dq_sdk, command, docking, last_action_policy,
                 obs_dim: int = 46) -> np.ndarray:
    """One-step observation of size obs_dim (46 with D, 45 without)."""
    if obs_dim not in (45, 46):
        raise ValueError(f"obs_dim must be 45 or 46, got {obs_dim}")
    q_pol = sdk_to_policy(q_sdk)
    dq_pol = sdk_to_policy(dq_sdk)
    last = np.clip(np.asarray(last_action_policy, dtype=np.float64), -CLIP_ACTIONS, CLIP_ACTIONS)
    parts = [
        np.asarray(command, dtype=np.float64) * np.asarray(COMMAND_SCALE),
        np.asarray(gyro, dtype=np.float64) * ANG_VEL_SCALE,
        projected_gravity(quat_wxyz),
        (q_pol - np.asarray(DEFAULT_JOINT_POS_POLICY)) * DOF_POS_SCALE,
        dq_pol * DOF_VEL_SCALE,
        last,
    ]
    if obs_dim == 46:
        parts.append(np.array([float(docking)]))
    obs = np.concatenate(parts)
    assert obs.shape == (obs_dim,)
    return np.clip(obs, -CLIP_OBS, CLIP_OBS)


class History:
    """Newest-first history of one-step observations."""

    def __init__(self, obs_dim: int, history_len: int = HISTORY_LEN, start: str = "zeros"):
        if start not in HISTORY_STARTS:
            raise ValueError(f"start must be one of {HISTORY_STARTS}, got {start!r}")
        self.obs_dim = obs_dim
        self.history_len = history_len
        self.start = start
        self.buf = np.zeros(obs_dim * history_len)
        self.pushed = 0

    def push(self, obs) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape != (self.obs_dim,):
            raise ValueError(f"expected {self.obs_dim} values, got shape {obs.shape}")
        if self.pushed == 0 and self.start == "first":
            self.buf = np.tile(obs, self.history_len)
        else:
            self.buf = np.concatenate([obs, self.buf[: -self.obs_dim]])
        self.pushed += 1
        return self.buf.copy()


def run_sequence(steps, obs_dim: int, history_len: int = HISTORY_LEN, start: str = "zeros"):
    """Feed states through the builder; returns a list of (one_step_obs, history) per step.

    Each step is a dict with quat_wxyz, gyro, q_sdk, dq_sdk, command, docking and
    action_out_policy (the network output at that step, fed back as last action at the next).
    """
    hist = History(obs_dim, history_len, start)
    last_action = np.zeros(12)
    out = []
    for s in steps:
        obs = one_step_obs(s["quat_wxyz"], s["gyro"], s["q_sdk"], s["dq_sdk"], s["command"],
                           s["docking"], last_action, obs_dim)
        out.append((obs, hist.push(obs)))
        last_action = np.clip(np.asarray(s["action_out_policy"], dtype=np.float64),
                              -CLIP_ACTIONS, CLIP_ACTIONS)
    return out


# ----------------------------------------------------------------------------- fixture

def _f32(values) -> list[float]:
    """Round to float32 so that a reader in single precision gets exactly the same inputs."""
    return [float(v) for v in np.asarray(values, dtype=np.float32).reshape(-1)]


def _quat_from_rpy(roll, pitch, yaw) -> np.ndarray:
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def make_steps(num_steps: int = 20, seed: int = FIXTURE_SEED) -> list[dict]:
    """Varied, non-symmetric robot states in SDK order."""
    rng = np.random.Generator(np.random.PCG64(seed))
    default_sdk = np.asarray(DEFAULT_JOINT_POS_POLICY)[SDK_TO_POLICY]  # the permutation is an involution
    # a fixed, distinct offset per joint so that any wrong permutation changes the result
    joint_bias = np.linspace(-0.33, 0.29, 12)[rng.permutation(12)]
    commands = [(0.5, 0.0, 0.0), (0.8, -0.3, 0.6), (0.3, 0.05, 0.05), (-0.4, 0.5, -1.2)]
    steps = []
    for t in range(num_steps):
        if t in (4, 11):
            q = rng.standard_normal(4)  # an arbitrary attitude, w possibly negative
        else:
            q = _quat_from_rpy(rng.uniform(-0.25, 0.25), rng.uniform(-0.3, 0.3), rng.uniform(-np.pi, np.pi))
            if t % 3 == 2:
                q = -q  # same attitude, other sign
        q = q / np.linalg.norm(q)
        gyro = rng.normal(0.0, 0.6, 3)
        q_sdk = default_sdk + joint_bias + rng.normal(0.0, 0.05, 12)
        dq_sdk = rng.normal(0.0, 4.0, 12) + np.arange(12) * 0.37
        if t == 7:
            dq_sdk[2] = 3000.0    # FR_calf: 150 after scaling -> clipped to 100
            dq_sdk[10] = -2600.0  # RL_thigh: -130 -> clipped to -100
        if t == 15:
            gyro[1] = 520.0       # 130 after scaling -> clipped
        action = rng.normal(0.0, 0.7, 12)
        if t == 9:
            action[4] = 150.0     # fed back at step 10 clipped to 100
            action[11] = -250.0
        docking = 1 if 8 <= t <= 13 else 0
        steps.append({
            "quat_wxyz": _f32(q),
            "gyro": _f32(gyro),
            "q_sdk": _f32(q_sdk),
            "dq_sdk": _f32(dq_sdk),
            "command": _f32(commands[(t // 5) % len(commands)]),
            "docking": docking,
            "action_out_policy": _f32(action),
        })
    return steps


def build_fixture() -> dict:
    steps = make_steps()
    sequences = []
    for obs_dim in (46, 45):
        for start in HISTORY_STARTS:
            results = run_sequence(steps, obs_dim, HISTORY_LEN, start)
            seq_steps = []
            for s, (obs, hist) in zip(steps, results):
                seq_steps.append({**s, "expected_obs": [float(v) for v in obs],
                                  "expected_history": [float(v) for v in hist]})
            sequences.append({"obs_dim": obs_dim, "history_len": HISTORY_LEN,
                              "history_start": start, "steps": seq_steps})
    return {
        "default_joint_pos_rad_policy": list(DEFAULT_JOINT_POS_POLICY),
        "sdk_to_policy": list(SDK_TO_POLICY),
        "scales": {"command": list(COMMAND_SCALE), "ang_vel": ANG_VEL_SCALE,
                   "dof_pos": DOF_POS_SCALE, "dof_vel": DOF_VEL_SCALE},
        "clip_obs": CLIP_OBS,
        "clip_actions": CLIP_ACTIONS,
        "sequences": sequences,
    }


_NUM_LIST = re.compile(r"\[\s*(-?[0-9][-+0-9.eE]*(?:,\s*-?[0-9][-+0-9.eE]*)*)\s*\]")


def dumps_fixture(obj) -> str:
    """JSON with every list of numbers on one line (readable, diff-friendly, deterministic)."""
    text = json.dumps(obj, indent=2, allow_nan=False)
    return _NUM_LIST.sub(lambda m: "[" + ", ".join(p.strip() for p in m.group(1).split(",")) + "]",
                         text) + "\n"


def json_close(a, b, rel: float = 1e-12) -> bool:
    """Structural equality of parsed JSON with a relative tolerance on floats: regenerating on
    another CPU may differ in the last bit of a libm function, which is not a change."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(json_close(a[k], b[k], rel) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(json_close(x, y, rel) for x, y in zip(a, b))
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, float) or isinstance(b, float):
        return abs(a - b) <= rel * max(1.0, abs(a), abs(b))
    return a == b


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_FIXTURE, help="fixture path to write")
    ap.add_argument("--check", action="store_true",
                    help="do not write; exit 1 if the file differs from what would be written")
    args = ap.parse_args(argv)
    text = dumps_fixture(build_fixture())
    if args.check:
        same = args.out.exists() and (args.out.read_text() == text or
                                      json_close(json.loads(args.out.read_text()), json.loads(text)))
        print(f"{args.out}: {'up to date' if same else 'DIFFERS'}")
        return 0 if same else 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
