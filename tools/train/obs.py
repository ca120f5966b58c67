"""Batched HIM-HA observation builder (numpy), written from the policy contract.

One-step observation, policy joint order (FL, FR, RL, RR), N = 46:
    [0:3] command * (2, 2, 0.25)   [3:6] gyro * 0.25   [6:9] projected gravity
    [9:21] q - q_default   [21:33] dq * 0.05   [33:45] last action (clipped)   [45] D
Every entry clipped to +-100. History: 6 steps, newest first, zeros at start.
"""

from __future__ import annotations

import numpy as np

OBS_DIM = 46
HISTORY_LEN = 6
COMMAND_SCALE = np.array([2.0, 2.0, 0.25])
ANG_VEL_SCALE = 0.25
DOF_POS_SCALE = 1.0
DOF_VEL_SCALE = 0.05
LIN_VEL_SCALE = 2.0
CLIP_OBS = 100.0
CLIP_ACTIONS = 100.0
SDK_TO_POLICY = np.array([3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8])
DEFAULT_POSE_POLICY = np.array([0.0, 0.8, -1.5] * 4)

# HIMLoco's noise (uniform in +-scale), already multiplied by the observation scales
NOISE = {"ang_vel": 0.2 * ANG_VEL_SCALE, "gravity": 0.05, "dof_pos": 0.01 * DOF_POS_SCALE,
         "dof_vel": 1.5 * DOF_VEL_SCALE}


def projected_gravity(quat_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) Unitree/MuJoCo quaternions (w, x, y, z) -> (..., 3) gravity in the body frame."""
    w, x, y, z = (quat_wxyz[..., i] for i in range(4))
    return np.stack([2.0 * (w * y - x * z), -2.0 * (w * x + y * z), 1.0 - 2.0 * (w * w + z * z)], -1)


def quat_rotate_inverse(quat_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R(q)^T v for batches: world vector -> body frame."""
    w = quat_wxyz[..., :1]
    u = quat_wxyz[..., 1:4]
    t = 2.0 * np.cross(u, v)
    return v - w * t + np.cross(u, t)


def quat_rotate(quat_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R(q) v: body vector -> world frame."""
    w = quat_wxyz[..., :1]
    u = quat_wxyz[..., 1:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def one_step(command, gyro, quat_wxyz, q_sdk, dq_sdk, last_action_policy, docking,
             rng: np.random.Generator | None = None, noise_level: float = 0.0) -> np.ndarray:
    """(E, 46) observations from batched robot signals (joints in SDK order)."""
    e = q_sdk.shape[0]
    obs = np.empty((e, OBS_DIM))
    obs[:, 0:3] = command * COMMAND_SCALE
    obs[:, 3:6] = gyro * ANG_VEL_SCALE
    obs[:, 6:9] = projected_gravity(quat_wxyz)
    obs[:, 9:21] = (q_sdk[:, SDK_TO_POLICY] - DEFAULT_POSE_POLICY) * DOF_POS_SCALE
    obs[:, 21:33] = dq_sdk[:, SDK_TO_POLICY] * DOF_VEL_SCALE
    obs[:, 33:45] = np.clip(last_action_policy, -CLIP_ACTIONS, CLIP_ACTIONS)
    obs[:, 45] = docking
    if rng is not None and noise_level > 0.0:
        u = lambda n: rng.uniform(-1.0, 1.0, (e, n)) * noise_level  # noqa: E731
        obs[:, 3:6] += u(3) * NOISE["ang_vel"]
        obs[:, 6:9] += u(3) * NOISE["gravity"]
        obs[:, 9:21] += u(12) * NOISE["dof_pos"]
        obs[:, 21:33] += u(12) * NOISE["dof_vel"]
    return np.clip(obs, -CLIP_OBS, CLIP_OBS)


def push_history(history: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Newest first: [obs, history[:, :-N]]."""
    n = obs.shape[1]
    out = np.empty_like(history)
    out[:, :n] = obs
    out[:, n:] = history[:, :-n]
    return out
