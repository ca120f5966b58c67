"""The comparison a user would make: himha's policy step and control loop written in Python.

    python3 tools/py_policy_bench.py step --model policies/himha_test.onnx [--n 20000] [--json]
    python3 tools/py_policy_bench.py loop --robot 127.0.0.1:18007 --seconds 20 [--json]

`step` times one policy step as the loop runs it: the observation (tools/obs_reference.py, numpy),
onnxruntime with one thread, clip, joint targets and the PD torques; and the onnxruntime call
alone. `loop` is a 500 Hz loop against a himha plant (`himha plant --config config/stub.toml`):
absolute deadlines, drain the socket, decode the newest LowState (CRC checked), the policy step
every 10th tick, PD every tick, encode a LowCmd (CRC) and send it. It has no supervisor, mode
machine, IPC or snapshots: it is a lower bound on what the same loop costs in Python (its CRC is
plain Python, as the standard library has none of this polynomial: most of a non-policy tick's
time). Both print
percentiles of single samples (p99.9 only from 10 000 samples up) and CPU time per tick.
`cargo bench --bench py_compare` runs both beside himha's and prints the ratios.
"""

from __future__ import annotations

import argparse
import json
import socket
import struct
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import obs_reference as obs_ref  # noqa: E402

# The wire layout (src/robot/wire.rs).
LOWCMD_LEN = 610
LOWSTATE_LEN = 771
LEVEL_LOW = 0xFF
MODE_SERVO = 0x0A
POS_STOP_F = 2.146e9
VEL_STOP_F = 16000.0
CMD_MOTORS_AT = 10
MOTOR_CMD_LEN = 27
CMD_CRC_AT = 606
ST_IMU_AT = 10
ST_MOTORS_AT = 63
MOTOR_STATE_LEN = 32
ST_CRC_AT = 767
TAU_SCALE = 256.0
TAU_MAX_NM = 32767 / TAU_SCALE

# Figures of the Aliengo defaults; they do not change the timing.
ACTION_SCALE = 0.25
KP = 40.0
KD = 1.0
TORQUE_LIMIT_NM = 33.5
DEFAULT_POSE_SDK = np.array([0.0, 0.8, -1.5] * 4)
POLICY_TO_SDK = np.argsort(obs_ref.SDK_TO_POLICY)
DECIMATION = 10
MIN_COUNT_FOR_P999 = 10_000


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        c = i << 24
        for _ in range(8):
            c = ((c << 1) ^ 0x04C11DB7) if c & 0x80000000 else (c << 1)
        table.append(c & 0xFFFFFFFF)
    return table


CRC_TABLE = _crc_table()


def crc32_frame(frame: bytes) -> int:
    """Unitree's word-wise CRC: CRC-32/MPEG-2 over each leading 4-byte word byte-reversed."""
    words = (len(frame) >> 2) - 1
    crc = 0xFFFFFFFF
    for (w,) in struct.iter_unpack("<I", frame[: words * 4]):
        for b in w.to_bytes(4, "big"):
            crc = ((crc << 8) & 0xFFFFFFFF) ^ CRC_TABLE[(crc >> 24) ^ b]
    return crc


def decode_state(frame: bytes):
    """The fields the policy reads, or None for a frame the loop must refuse."""
    if len(frame) != LOWSTATE_LEN or frame[0] != LEVEL_LOW:
        return None
    if struct.unpack_from("<I", frame, ST_CRC_AT)[0] != crc32_frame(frame):
        return None
    quat = struct.unpack_from("<4f", frame, ST_IMU_AT)
    gyro = struct.unpack_from("<3f", frame, ST_IMU_AT + 16)
    q = np.empty(12)
    dq = np.empty(12)
    for i in range(12):
        q[i], dq[i] = struct.unpack_from("<2f", frame, ST_MOTORS_AT + MOTOR_STATE_LEN * i + 1)
    return quat, gyro, q, dq


def encode_torques(tau_sdk) -> bytes:
    """A LowCmd carrying feed-forward torques (host PD), CRC filled in."""
    out = bytearray(LOWCMD_LEN)
    out[0] = LEVEL_LOW
    for i in range(20):
        at = CMD_MOTORS_AT + MOTOR_CMD_LEN * i
        tau = float(tau_sdk[i]) if i < 12 else 0.0
        tau_fixed = int(max(-TAU_MAX_NM, min(TAU_MAX_NM, tau)) * TAU_SCALE)
        struct.pack_into("<Bffhhh", out, at, MODE_SERVO, POS_STOP_F, VEL_STOP_F, tau_fixed, 0, 0)
    struct.pack_into("<I", out, CMD_CRC_AT, crc32_frame(bytes(out)))
    return bytes(out)


def session(model: str):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])


class Policy:
    """Observation -> network -> clipped action -> joint targets, as himha's PolicyRunner."""

    def __init__(self, model: str):
        self.sess = session(model)
        inp = self.sess.get_inputs()[0]
        self.input_name = inp.name
        self.input_len = int(inp.shape[-1])
        self.obs_dim = 46 if self.input_len % 46 == 0 else 45
        self.history = obs_ref.History(self.obs_dim, self.input_len // self.obs_dim)
        self.last_action = np.zeros(12)
        self.q_target = DEFAULT_POSE_SDK.copy()

    def run_network(self, x: np.ndarray):
        return self.sess.run(None, {self.input_name: x})

    def step(self, quat, gyro, q, dq, command, docking) -> np.ndarray:
        obs = obs_ref.one_step_obs(quat, gyro, q, dq, command, docking, self.last_action,
                                   self.obs_dim)
        x = self.history.push(obs).astype(np.float32).reshape(1, -1)
        actions = np.clip(self.run_network(x)[0][0], -obs_ref.CLIP_ACTIONS, obs_ref.CLIP_ACTIONS)
        self.last_action = actions.astype(np.float64)
        self.q_target = DEFAULT_POSE_SDK + ACTION_SCALE * actions[POLICY_TO_SDK]
        return self.q_target


def pd(q_target, q, dq) -> np.ndarray:
    return np.clip(KP * (q_target - q) - KD * dq, -TORQUE_LIMIT_NM, TORQUE_LIMIT_NM)


def percentiles(ns: list[float]) -> dict:
    a = np.sort(np.asarray(ns, dtype=np.float64))
    n = len(a)

    def at(q):
        return float(a[min(int(n * q), n - 1)]) / 1e3

    return {
        "count": n,
        "mean_us": float(a.mean()) / 1e3,
        "p50_us": at(0.5),
        "p99_us": at(0.99),
        "p999_us": at(0.999) if n >= MIN_COUNT_FOR_P999 else None,
        "max_us": float(a[-1]) / 1e3,
    }


def bench_step(model: str, n: int) -> dict:
    pol = Policy(model)
    quat = np.array([0.99, 0.01, 0.13, 0.0])
    q = DEFAULT_POSE_SDK.copy()
    dq = np.full(12, 0.2)
    step_ns, run_ns = [], []
    clock = time.perf_counter_ns
    for k in range(n + 1000):
        gyro = np.array([(k % 100) * 1e-3, -0.1, 0.02])
        t0 = clock()
        target = pol.step(quat, gyro, q, dq, [0.3, 0.0, 0.1], k % 2)
        pd(target, q, dq)
        t1 = clock()
        if k >= 1000:
            step_ns.append(t1 - t0)
    x = np.zeros((1, pol.input_len), dtype=np.float32)
    for k in range(n + 1000):
        t0 = clock()
        pol.run_network(x)
        t1 = clock()
        if k >= 1000:
            run_ns.append(t1 - t0)
    clock_ns = []
    for _ in range(20_000):
        t0 = clock()
        clock_ns.append(clock() - t0)
    import onnxruntime

    return {
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "onnxruntime": onnxruntime.__version__,
        "clock_read_pair_ns": float(np.median(clock_ns)),
        "step": percentiles(step_ns),
        "onnxruntime_run": percentiles(run_ns),
    }


def run_loop(robot: str, seconds: float, model: str, rate_hz: float = 500.0) -> dict:
    host, port = robot.rsplit(":", 1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.connect((host, int(port)))
    sock.setblocking(False)
    pol = Policy(model)
    period_ns = int(1e9 / rate_hz)
    tick = 0
    latest = None
    late = 0
    wall_ns = {True: [], False: []}
    cpu_ns = {True: [], False: []}
    q_target = DEFAULT_POSE_SDK.copy()
    cpu0, t_start = time.process_time(), time.monotonic_ns()
    deadline = t_start + period_ns
    end = t_start + int(seconds * 1e9)
    while True:
        now = time.monotonic_ns()
        if deadline > now:
            time.sleep((deadline - now) / 1e9)
        now = time.monotonic_ns()
        if now >= end:
            break
        if now - deadline > period_ns // 10:
            late += 1
        if now - deadline >= period_ns:
            deadline += (now - deadline) // period_ns * period_ns
        c0 = time.thread_time_ns()
        while True:
            try:
                frame = sock.recv(2048)
            except BlockingIOError:
                break
            st = decode_state(frame)
            if st is not None:
                latest = st
        policy = tick % DECIMATION == 0 and latest is not None
        if latest is not None:
            quat, gyro, q, dq = latest
            if policy:
                q_target = pol.step(quat, gyro, q, dq, [0.3, 0.0, 0.0], 0)
            tau = pd(q_target, q, dq)
        else:
            tau = np.zeros(12)
        try:
            sock.send(encode_torques(tau))
        except OSError:
            pass
        wall_ns[policy].append(time.monotonic_ns() - now)
        cpu_ns[policy].append(time.thread_time_ns() - c0)
        tick += 1
        deadline += period_ns
    elapsed_s = (time.monotonic_ns() - t_start) / 1e9
    cpu_s = time.process_time() - cpu0
    kinds = {}
    for name, key in (("policy_ticks", True), ("other_ticks", False)):
        if wall_ns[key]:
            kinds[name] = {"wall": percentiles(wall_ns[key]), "cpu": percentiles(cpu_ns[key])}
    return {
        "ticks": tick,
        "late_ticks": late,
        "seconds": elapsed_s,
        "process_cpu_s": cpu_s,
        "process_cpu_share": cpu_s / elapsed_s,
        **kinds,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("step", help="time the policy step")
    s.add_argument("--model", default=str(obs_ref.REPO_ROOT / "policies/himha_test.onnx"))
    s.add_argument("--n", type=int, default=20_000)
    s.add_argument("--json", action="store_true")
    lp = sub.add_parser("loop", help="a 500 Hz loop against a himha plant")
    lp.add_argument("--robot", required=True, help="the plant's HOST:PORT")
    lp.add_argument("--seconds", type=float, default=20.0)
    lp.add_argument("--model", default=str(obs_ref.REPO_ROOT / "policies/himha_test.onnx"))
    lp.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.cmd == "step":
        r = bench_step(args.model, args.n)
    else:
        r = run_loop(args.robot, args.seconds, args.model)
    if args.json:
        print(json.dumps(r))
    else:
        print(json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
