"""The UAV link's bytes, checked by an independent stack: `himha sim` on loopback, a Python zenoh
peer (eclipse-zenoh, the same 1.10 as the Rust crate) and the `rosbags` CDR decoder/encoder.

Nothing here shares code with the Rust side: messages are decoded with rosbags' ROS 2 Humble
type definitions, re-encoded, and compared byte for byte; the docking request is encoded by
rosbags too. Loopback only, no multicast, ports picked free, a unique IPC instance per test.
"""

import json
import math
import os
import signal
import socket
import struct
import subprocess
import threading
import time
import uuid
from pathlib import Path

import pytest

# A missing interop dependency is a broken CI, not a pass: import, do not skip.
import zenoh  # noqa: E402
from rosbags import typesys  # noqa: E402

from conftest import REPO_ROOT  # noqa: E402

TYPESTORE = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)
IMU = "sensor_msgs/msg/Imu"
TWIST = "geometry_msgs/msg/TwistStamped"
BOOL = "std_msgs/msg/Bool"
STRING = "std_msgs/msg/String"
IMU_KEY = "quadruped/imu"
VELOCITY_KEY = "quadruped/velocity"
STATUS_KEY = "quadruped/docking/status"
REQUEST_KEY = "quadruped/docking/request"
TILT_PITCH_DEG = 15.0  # config/stub.toml's stand


def free_port():
    """A loopback TCP port for the link's zenoh listener. `himha sim` does not tell which port a
    `:0` listener got, so the port is picked here and released: a race only if another process
    binds this very port in the moment between, and the kernel hands ephemeral ports out in turn,
    not this one again at once."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def himha_bin():
    """The built binary (HIMHA_BIN, or `cargo build` here)."""
    if os.environ.get("HIMHA_BIN"):
        return Path(os.environ["HIMHA_BIN"])
    subprocess.run(
        ["cargo", "build", "--quiet", "--bin", "himha"],
        cwd=REPO_ROOT,
        check=True,
        timeout=1800,
    )
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO_ROOT / "target"))
    return target / "debug" / "himha"


class Sim:
    """`himha sim --script none` with its own ports and IPC instance."""

    def __init__(self, himha_bin, tmp_path, *, publish_always, status_format):
        self.bin = himha_bin
        self.zenoh_port = free_port()
        self.instance = f"pyuav-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        model = REPO_ROOT / "policies" / "himha_test.onnx"
        cfg = tmp_path / "sim.toml"
        cfg.write_text(
            f"""
[robot]
address = "127.0.0.1:0"
bind = "127.0.0.1:0"
[policy]
model = "{model}"
[modes]
stand_duration_s = 0.5
[safety]
silence_timeout_ms = 400.0
[ipc]
instance = "{self.instance}"
[link]
enabled = true
listen = ["tcp/127.0.0.1:{self.zenoh_port}"]
publish_always = {str(publish_always).lower()}
status_format = "{status_format}"
status_idle_rate_hz = 10.0
lease_s = 0.5
[plant]
tilt_pitch_deg = {TILT_PITCH_DEG}
"""
        )
        self.proc = subprocess.Popen(
            [str(himha_bin), "sim", "--config", str(cfg), "--script", "none", "--duration", "60"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    def cli(self, *args):
        return subprocess.run(
            [str(self.bin), *args, "--instance", self.instance],
            capture_output=True,
            text=True,
            timeout=20,
        )

    def state(self):
        r = self.cli("status", "--json")
        return json.loads(r.stdout) if r.returncode == 0 else None

    def wait_state(self, what, ok, timeout=15.0):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            s = self.state()
            if s is not None and ok(s):
                return s
            time.sleep(0.05)
        pytest.fail(f"timed out waiting for {what}; last state: {self.state()}")

    def stop(self):
        """SIGINT, then the printed summary (it ends with the link report). Past 30 s it is
        killed and the test fails with what it printed."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate(timeout=10)
            pytest.fail(f"himha sim did not stop within 30 s of SIGINT (killed):\n{out}\n{err}")
        finally:
            if self.proc.poll() is None:
                self.proc.kill()


@pytest.fixture
def sim_factory(himha_bin, tmp_path):
    sims = []

    def make(**kw):
        s = Sim(himha_bin, tmp_path, **kw)
        sims.append(s)
        return s

    yield make
    # Each is stopped even when the test failed; one that will not stop is killed.
    for s in sims:
        if s.proc.returncode is None:
            s.stop()


class Uav:
    """A Python zenoh peer: connect only, no listener, no scouting."""

    def __init__(self, port):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        self.session = zenoh.open(conf)
        self.lock = threading.Lock()
        self.got = {IMU_KEY: [], VELOCITY_KEY: [], STATUS_KEY: []}
        self.subs = [
            self.session.declare_subscriber(key, self._keep(key)) for key in self.got
        ]

    def _keep(self, key):
        def cb(sample):
            att = sample.attachment
            with self.lock:
                self.got[key].append(
                    (sample.payload.to_bytes(), att.to_bytes() if att is not None else None)
                )

        return cb

    def messages(self, key):
        with self.lock:
            return list(self.got[key])

    def wait_count(self, key, n, timeout=20.0):
        t0 = time.monotonic()
        while len(self.messages(key)) < n:
            if time.monotonic() - t0 > timeout:
                pytest.fail(f"{key}: {len(self.messages(key))} of {n} messages")
            time.sleep(0.02)
        return self.messages(key)

    def put_bool(self, value):
        msg = TYPESTORE.types[BOOL](data=value)
        self.session.put(REQUEST_KEY, bytes(TYPESTORE.serialize_cdr(msg, BOOL)))

    def close(self):
        for s in self.subs:
            s.undeclare()
        self.session.close()


def status_of(payload, status_format):
    if status_format == "ros_string":
        return json.loads(TYPESTORE.deserialize_cdr(payload, STRING).data)
    return json.loads(payload)


def attachment_seq(att):
    assert att is not None and len(att) == 16
    seq, sent_ns = struct.unpack("<QQ", att)
    return seq, sent_ns


def test_imu_and_velocity_are_exact_ros2_cdr(sim_factory):
    sim = sim_factory(publish_always=True, status_format="json")
    uav = Uav(sim.zenoh_port)
    try:
        imus = uav.wait_count(IMU_KEY, 60)
        twists = uav.wait_count(VELOCITY_KEY, 60)
        statuses = uav.wait_count(STATUS_KEY, 5)
    finally:
        uav.close()

    half = math.radians(TILT_PITCH_DEG) / 2
    stamps = {}
    in_order = []
    seqs = []
    for raw, att in imus:
        msg = TYPESTORE.deserialize_cdr(raw, IMU)
        # Byte for byte what a ROS 2 publisher would have sent.
        assert bytes(TYPESTORE.serialize_cdr(msg, IMU)) == raw
        assert raw[:4] == b"\x00\x01\x00\x00"
        assert msg.header.frame_id == "quadruped_imu"
        o = msg.orientation
        assert abs(o.x) < 1e-3 and abs(o.z) < 1e-3
        assert abs(o.y - math.sin(half)) < 1e-3 and abs(o.w - math.cos(half)) < 1e-3
        for cov in (
            msg.orientation_covariance,
            msg.angular_velocity_covariance,
            msg.linear_acceleration_covariance,
        ):
            assert list(cov) == [0.0] * 9
        a = msg.linear_acceleration
        assert abs(math.sqrt(a.x**2 + a.y**2 + a.z**2) - 9.81) < 0.05
        # The stand is still: the gyroscope shows noise only.
        w = msg.angular_velocity
        assert math.sqrt(w.x**2 + w.y**2 + w.z**2) < 0.05
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        assert abs(stamp_ns * 1e-9 - time.time()) < 30
        stamps[stamp_ns] = (w.x, w.y, w.z)
        in_order.append(stamp_ns)
        seq, sent_ns = attachment_seq(att)
        assert sent_ns >= stamp_ns
        seqs.append(seq)
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert all(b > a for a, b in zip(in_order, in_order[1:])), "stamps rise"
    period_s = (in_order[-1] - in_order[0]) * 1e-9 / (len(in_order) - 1)
    assert 0.8 / 50 < period_s < 1.2 / 50

    matched = 0
    for raw, att in twists:
        msg = TYPESTORE.deserialize_cdr(raw, TWIST)
        assert bytes(TYPESTORE.serialize_cdr(msg, TWIST)) == raw
        assert msg.header.frame_id == "quadruped_imu"
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if stamp_ns in stamps:
            # angular = the IMU's gyroscope of the same frame.
            a = msg.twist.angular
            assert (a.x, a.y, a.z) == stamps[stamp_ns]
            matched += 1
        v = msg.twist.linear
        assert all(math.isfinite(x) for x in (v.x, v.y, v.z))
    assert matched >= 50

    st = status_of(statuses[-1][0], "json")
    assert st["service"] is True and st["mode"] == "Passive" and st["docking"] is False
    assert st["ready"] is False
    assert st["calm_metric"] == pytest.approx(math.radians(TILT_PITCH_DEG), abs=0.05)

    out, _ = sim.stop()
    assert "UAV link:" in out and "0 malformed" in out


def test_a_ros2_bool_docks_the_robot_and_the_status_is_a_ros2_string(sim_factory):
    sim = sim_factory(publish_always=False, status_format="ros_string")
    uav = Uav(sim.zenoh_port)
    try:
        sim.wait_state("the service", lambda s: s["mode"] == "Passive", timeout=30)
        r = sim.cli("stand")
        assert r.returncode == 0, r.stdout + r.stderr
        sim.wait_state("the stand", lambda s: s["ramp_done"])
        # `walk` runs in the foreground for --for; a short one leaves the robot in Locomotion.
        r = sim.cli("walk", "--vx", "0", "--for", "0.2")
        assert r.returncode == 0, r.stdout + r.stderr
        sim.wait_state("Locomotion", lambda s: s["mode"] == "Locomotion")
        assert len(uav.messages(IMU_KEY)) == 0

        stop = threading.Event()

        def refresh():
            while not stop.is_set():
                uav.put_bool(True)
                time.sleep(0.1)

        t = threading.Thread(target=refresh, daemon=True)
        t.start()
        try:
            s = sim.wait_state(
                "Docking with D = 1",
                lambda s: s["mode"] == "Docking" and s["obs_docking_signal"] == 1.0,
            )
            assert s["lease_valid"]
            imus = uav.wait_count(IMU_KEY, 20)
            for raw, _ in imus:
                TYPESTORE.deserialize_cdr(raw, IMU)
            st = status_of(uav.messages(STATUS_KEY)[-1][0], "ros_string")
            assert st["docking"] is True and st["mode"] == "Docking"
        finally:
            stop.set()
            t.join(timeout=5)
            assert not t.is_alive(), "the refresher is still in a put 5 s after its stop"

        uav.put_bool(False)
        sim.wait_state("Locomotion again", lambda s: s["mode"] == "Locomotion", timeout=5)
        time.sleep(0.3)
        st = status_of(uav.messages(STATUS_KEY)[-1][0], "ros_string")
        assert st["docking"] is False and st["mode"] == "Locomotion"
        assert st["requests_rejected"] == 0
    finally:
        uav.close()
    out, _ = sim.stop()
    assert "UAV link:" in out and "1 off" in out
