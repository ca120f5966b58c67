"""The Python loop's wire codec agrees with himha's frames, and its policy step runs."""

from pathlib import Path
import struct

import numpy as np

import py_policy_bench as pb

ROOT = Path(__file__).resolve().parents[2]


def test_crc_and_decode_agree_with_a_recorded_state_frame():
    frame = (ROOT / "tests/vectors/lowstate_example_771.bin").read_bytes()
    assert struct.unpack_from("<I", frame, pb.ST_CRC_AT)[0] == pb.crc32_frame(frame)
    quat, gyro, q, dq = pb.decode_state(frame)
    assert abs(np.linalg.norm(quat) - 1.0) < 1e-3
    broken = bytearray(frame)
    broken[100] ^= 1
    assert pb.decode_state(bytes(broken)) is None


def test_an_encoded_command_carries_its_torques_and_a_valid_crc():
    tau = np.linspace(-3.0, 3.0, 12)
    frame = pb.encode_torques(tau)
    assert len(frame) == pb.LOWCMD_LEN
    assert struct.unpack_from("<I", frame, pb.CMD_CRC_AT)[0] == pb.crc32_frame(frame)
    tau_fixed = struct.unpack_from("<h", frame, pb.CMD_MOTORS_AT + 9)[0]
    assert tau_fixed == int(-3.0 * pb.TAU_SCALE)


def test_the_step_bench_reports_single_call_percentiles():
    r = pb.bench_step(str(ROOT / "policies/himha_test.onnx"), 200)
    assert r["step"]["count"] == 200
    assert r["step"]["p999_us"] is None, "200 samples have no p99.9"
    assert 0 < r["step"]["p50_us"] <= r["step"]["p99_us"] <= r["step"]["max_us"]
