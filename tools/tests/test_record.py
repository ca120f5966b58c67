"""`himha record` beside `himha sim`, read back with the independent Python `mcap` reader and
`mcap-ros2-support`'s CDR decoder: message counts against the loop's ticks, decoded IMU
messages, and a recorder killed with SIGKILL leaving a file the reader still opens."""

import json
import math
import os
import re
import signal
import subprocess
import time
import uuid
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from conftest import REPO_ROOT

PER_TICK = ["/himha/imu", "/himha/joint_states", "/himha/joint_commands", "/himha/state"]


def sim_config(tmp_path: Path) -> Path:
    """The sim configuration on free ports, with a silence timeout for shared CI cores."""
    cfg = tmp_path / "sim.toml"
    cfg.write_text(
        f"""
[robot]
address = "127.0.0.1:0"
bind = "127.0.0.1:0"
[policy]
model = "{REPO_ROOT / 'policies' / 'himha_test.onnx'}"
[safety]
silence_timeout_ms = 400.0
[link]
enabled = false
[plant]
tilt_pitch_deg = 15.0
[record]
chunk_interval_s = 0.25
"""
    )
    return cfg


@pytest.fixture
def children():
    """The processes a test starts: whatever is still running at its end, passed or failed, is
    killed (and reaped, bounded)."""
    procs = []
    yield procs
    for p in procs:
        if p.poll() is None:
            p.kill()
        try:
            p.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            pass


def start(himha: Path, tmp_path: Path, duration_s: float, children: list):
    inst = f"pyrec-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    out = tmp_path / "rec"
    env = dict(os.environ, HIMHA_LOG="warn")
    sim = subprocess.Popen(
        [himha, "sim", "--config", sim_config(tmp_path), "--duration", str(duration_s),
         "--no-link", "--instance", inst],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    children.append(sim)
    rec = subprocess.Popen(
        [himha, "record", "--config", sim_config(tmp_path), "--instance", inst, "--out", out],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    children.append(rec)
    return sim, rec, out


def loop_ticks(sim_stdout: str) -> int:
    m = re.search(r"^loop: (\d+) ticks", sim_stdout, re.M)
    assert m, sim_stdout
    return int(m.group(1))


def read_all(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        by_topic = {}
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append(message)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        f.seek(0)
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        imu = [d for _s, _c, _m, d in reader.iter_decoded_messages(topics=["/himha/imu"])]
    return by_topic, meta, imu


def check_imu(imu):
    assert imu, "decoded IMU messages"
    for m in imu[:: max(1, len(imu) // 200)]:
        o = m.orientation
        assert abs(o.x**2 + o.y**2 + o.z**2 + o.w**2 - 1.0) < 1e-5
        assert m.header.stamp.sec > 1_600_000_000  # UTC
        assert len(m.orientation_covariance) == 9
    # The stand is pitched 15°: gravity z = 1 − 2(w² + z²) = −cos 15°.
    o = imu[-1].orientation
    gz = 1.0 - 2.0 * (o.w**2 + o.z**2)
    assert abs(gz + math.cos(math.radians(15.0))) < 2e-3, gz


def test_a_sim_run_is_recorded_and_reads_back(himha, tmp_path, children):
    sim, rec, out = start(himha, tmp_path, 6.0, children)
    sim_out, sim_err = sim.communicate(timeout=120)
    assert sim.returncode == 0, sim_err
    rec_out, rec_err = rec.communicate(timeout=60)
    assert rec.returncode == 0, rec_err
    ticks = loop_ticks(sim_out)
    files = sorted(out.glob("*.mcap"))
    assert len(files) == 1, (files, rec_out)
    assert re.fullmatch(r"himha-pyrec-.*-\d{8}T\d{6}\.\d{3}Z\.mcap", files[0].name)

    by_topic, meta, imu = read_all(files[0])
    m = meta["himha.recorder"]
    first, last = int(m["first_tick"]), int(m["last_tick"])
    recorded, dropped = int(m["ticks_recorded"]), int(m["ticks_dropped"])
    repeated = int(m["ticks_repeated"])
    # The ticks the recorder saw, minus the ones it counted as dropped, are in the file.
    assert recorded == (last - first + 1) - dropped + repeated
    for topic in PER_TICK:
        assert len(by_topic[topic]) == recorded, topic
    # It saw the loop to its last tick, and (on an idle machine) lost nothing.
    assert last + repeated == ticks - 1, (m, ticks)
    assert dropped <= ticks // 100, m
    assert recorded >= 0.9 * ticks, (m, ticks)

    with open(files[0], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.chunk_indexes, "indexed at close"
    assert summary.statistics.message_count == sum(len(v) for v in by_topic.values())

    states = [json.loads(x.data) for x in by_topic["/himha/state"]]
    assert [s["tick"] for s in states][-1] == last
    steps = [json.loads(x.data) for x in by_topic["/himha/policy"]]
    assert len(steps) == states[-1]["policy_steps"] - states[0]["policy_steps"]
    assert all(len(s["obs"]) == 276 for s in steps)
    assert any(s["docking"] == 1 for s in steps), "the demo docks"
    check_imu(imu)


def test_a_recorder_killed_with_sigkill_leaves_a_readable_file(himha, tmp_path, children):
    sim, rec, out = start(himha, tmp_path, 6.0, children)
    deadline = time.monotonic() + 30
    while not list(out.glob("*.mcap")) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(3.0)
    rec.send_signal(signal.SIGKILL)
    rec.communicate(timeout=30)
    assert rec.returncode == -signal.SIGKILL
    sim.communicate(timeout=120)

    files = sorted(out.glob("*.mcap"))
    assert len(files) == 1
    by_topic, meta, imu = read_all(files[0])
    assert "himha.recorder" not in meta, "killed before closing"
    n = len(by_topic["/himha/imu"])
    # 3 s of recording with 0.25 s chunks: all but the last chunk's worth are on disk.
    assert n >= 2.5 * 500 * 0.8, n
    for topic in PER_TICK:
        assert len(by_topic[topic]) == n, topic
    seqs = [x.sequence for x in by_topic["/himha/imu"]]
    assert seqs == list(range(seqs[0], seqs[0] + n)), "consecutive ticks up to the cut"
    # The recorder's own counts, written once a second, survive too.
    assert by_topic["/himha/recorder"]
    check_imu(imu)
