"""The link's rmw_zenoh key style, checked against ROS 2's own rules by an independent stack.

- The RIHS01 type hashes are recomputed here by rosidl's rule (`calculate_type_hash`: SHA-256
  of the type description's JSON, referenced types included, default values left out), from
  the .msg field lists written out below; they must equal the values in rmw_zenoh's key
  documentation, rosbags' own implementation, and the constants himha uses.
- `himha sim` with `key_style = "rmw_zenoh"` joins a zenoh router (the role of rmw_zenohd) as a
  peer; a Python zenoh peer that knows only the documented format finds the node's liveliness
  tokens, checks every attachment (struct) and GID (XXH3-128 from the `xxhash` package, i.e.
  libxxhash, not the Rust crate himha uses), decodes the messages with rosbags, and docks the
  robot with a std_msgs/Bool that rosbags encodes and that carries its own attachment.

Loopback only, no multicast, ports picked free, a unique IPC instance per test.
"""

import hashlib
import json
import os
import re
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
import xxhash  # noqa: E402
import zenoh  # noqa: E402
from rosbags import typesys  # noqa: E402

from conftest import REPO_ROOT  # noqa: E402

# rosidl's FieldType ids (type_description_interfaces/msg/FieldType).
NESTED, INT32, UINT32, DOUBLE, BOOLEAN, STRING_T = 1, 6, 7, 11, 15, 17
ARRAY = 48  # + the element's id: a fixed-size array

# The .msg files, field by field: (name, type id, array capacity, nested type).
MSGS = {
    "builtin_interfaces/msg/Time": [("sec", INT32, 0, ""), ("nanosec", UINT32, 0, "")],
    "std_msgs/msg/Header": [
        ("stamp", NESTED, 0, "builtin_interfaces/msg/Time"),
        ("frame_id", STRING_T, 0, ""),
    ],
    "geometry_msgs/msg/Quaternion": [(c, DOUBLE, 0, "") for c in "xyzw"],
    "geometry_msgs/msg/Vector3": [(c, DOUBLE, 0, "") for c in "xyz"],
    "geometry_msgs/msg/Twist": [
        ("linear", NESTED, 0, "geometry_msgs/msg/Vector3"),
        ("angular", NESTED, 0, "geometry_msgs/msg/Vector3"),
    ],
    "geometry_msgs/msg/TwistStamped": [
        ("header", NESTED, 0, "std_msgs/msg/Header"),
        ("twist", NESTED, 0, "geometry_msgs/msg/Twist"),
    ],
    "sensor_msgs/msg/Imu": [
        ("header", NESTED, 0, "std_msgs/msg/Header"),
        ("orientation", NESTED, 0, "geometry_msgs/msg/Quaternion"),
        ("orientation_covariance", ARRAY + DOUBLE, 9, ""),
        ("angular_velocity", NESTED, 0, "geometry_msgs/msg/Vector3"),
        ("angular_velocity_covariance", ARRAY + DOUBLE, 9, ""),
        ("linear_acceleration", NESTED, 0, "geometry_msgs/msg/Vector3"),
        ("linear_acceleration_covariance", ARRAY + DOUBLE, 9, ""),
    ],
    "std_msgs/msg/Bool": [("data", BOOLEAN, 0, "")],
    "std_msgs/msg/String": [("data", STRING_T, 0, "")],
}

# As rmw_zenoh's key documentation (and shared/spec/rmw-zenoh.md) gives them.
DOCUMENTED = {
    "sensor_msgs/msg/Imu": "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b",
    "geometry_msgs/msg/TwistStamped": "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    "std_msgs/msg/Bool": "RIHS01_feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80193b62d74528f6c9",
}


def description(name):
    fields = [
        {
            "name": n,
            "type": {
                "type_id": tid,
                "capacity": cap,
                "string_capacity": 0,
                "nested_type_name": nested,
            },
        }
        for n, tid, cap, nested in MSGS[name]
    ]
    return {"type_name": name, "fields": fields}


def referenced(name, seen=None):
    seen = set() if seen is None else seen
    for _, _, _, nested in MSGS[name]:
        if nested and nested not in seen:
            seen.add(nested)
            referenced(nested, seen)
    return seen


def rihs01(name):
    """rosidl_generator_type_description.calculate_type_hash."""
    data = {
        "type_description": description(name),
        "referenced_type_descriptions": [description(r) for r in sorted(referenced(name))],
    }
    text = json.dumps(data, ensure_ascii=True, allow_nan=False, separators=(", ", ": "))
    return "RIHS01_" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def himha_types():
    """The (name, dds name, hash) of every RosType constant in src/link/rmw.rs."""
    src = (REPO_ROOT / "src" / "link" / "rmw.rs").read_text()
    found = re.findall(r'name: "([^"]+)",\s*dds_name: "([^"]+)",\s*hash: "([^"]+)"', src)
    return {name: (dds, h) for name, dds, h in found}


def dds_name(name):
    pkg, _, typ = name.split("/")
    return f"{pkg}::msg::dds_::{typ}_"


def test_type_hashes_follow_rosidls_rule():
    store = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
    ours = himha_types()
    assert set(ours) == {
        "sensor_msgs/msg/Imu",
        "geometry_msgs/msg/TwistStamped",
        "std_msgs/msg/String",
        "std_msgs/msg/Bool",
    }
    for name, (dds, h) in ours.items():
        computed = rihs01(name)
        assert computed == store.hash_rihs01(name), name
        assert h == computed, f"himha's {name}"
        assert dds == dds_name(name)
        if name in DOCUMENTED:
            assert computed == DOCUMENTED[name], name
    # Kilted's message definitions are the same: so are the hashes.
    kilted = typesys.get_typestore(typesys.Stores.ROS2_KILTED)
    for name in ours:
        assert kilted.hash_rihs01(name) == ours[name][1], name


def test_a_changed_field_changes_the_hash():
    """The recomputation is not a constant: one field type changed, another hash."""
    before = rihs01("std_msgs/msg/Bool")
    MSGS["std_msgs/msg/Bool"] = [("data", 3, 0, "")]  # uint8
    try:
        assert rihs01("std_msgs/msg/Bool") != before
    finally:
        MSGS["std_msgs/msg/Bool"] = [("data", BOOLEAN, 0, "")]


# --- himha sim in the rmw_zenoh style ----------------------------------------------------

TYPESTORE = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
DOMAIN = 5
TOPICS = {
    "imu": ("/quadruped/imu", "sensor_msgs/msg/Imu"),
    "velocity": ("/quadruped/velocity", "geometry_msgs/msg/TwistStamped"),
    "status": ("/quadruped/docking/status", "std_msgs/msg/String"),
    "request": ("/quadruped/docking/request", "std_msgs/msg/Bool"),
}


def data_key(which):
    topic, name = TOPICS[which]
    return f"{DOMAIN}/{topic.strip('/')}/{dds_name(name)}/{rihs01(name)}"


def gid(token):
    """XXH3-128 of the token, low 64 bits then high, little-endian."""
    return xxhash.xxh3_128(token.encode()).intdigest().to_bytes(16, "little")


def attachment(seq, gid16):
    return struct.pack("<qqB", seq, time.time_ns(), 16) + gid16


def parse_attachment(att):
    assert att is not None, "a sample without an attachment"
    assert len(att) == 33, len(att)
    seq, stamp_ns, n = struct.unpack_from("<qqB", att)
    assert n == 16
    return seq, stamp_ns, att[17:]


def free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zconf(mode, listen, connect):
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "true")
    return c


@pytest.fixture(scope="module")
def himha_bin():
    if os.environ.get("HIMHA_BIN"):
        return Path(os.environ["HIMHA_BIN"])
    subprocess.run(
        ["cargo", "build", "--quiet", "--bin", "himha"], cwd=REPO_ROOT, check=True, timeout=1800
    )
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO_ROOT / "target"))
    return target / "debug" / "himha"


@pytest.fixture
def router():
    """A zenoh router on loopback, as rmw_zenohd is on a ROS 2 machine."""
    for _ in range(5):
        ep = f"tcp/127.0.0.1:{free_port()}"
        try:
            r = zenoh.open(zconf("router", [ep], []))
            break
        except zenoh.ZError:
            continue
    else:
        pytest.fail("no free port for the router")
    yield ep
    r.close()


class Sim:
    def __init__(self, himha_bin, tmp_path, router_ep):
        self.bin = himha_bin
        self.instance = f"pyrmw-{os.getpid()}-{uuid.uuid4().hex[:8]}"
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
key_style = "rmw_zenoh"
ros_domain_id = {DOMAIN}
listen = ["tcp/127.0.0.1:0"]
connect = ["{router_ep}"]
status_idle_rate_hz = 10.0
lease_s = 0.5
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

    def wait_state(self, what, ok, timeout=15.0):
        t0 = time.monotonic()
        last = None
        while time.monotonic() - t0 < timeout:
            r = self.cli("status", "--json")
            last = json.loads(r.stdout) if r.returncode == 0 else None
            if last is not None and ok(last):
                return last
            time.sleep(0.05)
        pytest.fail(f"timed out waiting for {what}; last state: {last}")

    def stop(self):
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


class RosPeer:
    """What a ROS 2 node on the router would be, reduced to the documented format."""

    def __init__(self, router_ep):
        self.session = zenoh.open(zconf("peer", ["tcp/127.0.0.1:0"], [router_ep]))
        self.lock = threading.Lock()
        self.got = {k: [] for k in ("imu", "velocity", "status")}
        self.subs = [self.session.declare_subscriber(data_key(k), self._keep(k)) for k in self.got]
        zid = str(self.session.zid())
        qos = "::,1:,:,:,,"
        topic, name = TOPICS["request"]
        self.tokens = [
            f"@ros2_lv/{DOMAIN}/{zid}/0/0/NN/%/%/uav",
            f"@ros2_lv/{DOMAIN}/{zid}/0/1/MP/%/%/uav/{topic.replace('/', '%')}/"
            f"{dds_name(name)}/{rihs01(name)}/{qos}",
        ]
        self.gid = gid(self.tokens[1])
        self.declared = [self.session.liveliness().declare_token(t) for t in self.tokens]
        self.seq = 0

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

    def himha_tokens(self, timeout=10.0):
        """himha's tokens (this peer's own left out), split at '/'."""
        t0 = time.monotonic()
        while True:
            keys = [
                str(r.ok.key_expr)
                for r in self.session.liveliness().get(f"@ros2_lv/{DOMAIN}/**", timeout=2)
                if r.ok is not None
            ]
            theirs = [k.split("/") for k in keys if k not in self.tokens]
            if len(theirs) >= 5 or time.monotonic() - t0 > timeout:
                return theirs
            time.sleep(0.1)

    def put_bool(self, value, att="proper"):
        msg = TYPESTORE.types["std_msgs/msg/Bool"](data=value)
        payload = bytes(TYPESTORE.serialize_cdr(msg, "std_msgs/msg/Bool"))
        kw = {}
        if att == "proper":
            self.seq += 1
            kw["attachment"] = attachment(self.seq, self.gid)
        elif att == "old":
            kw["attachment"] = (
                b"\x0fsequence_number" + struct.pack("<q", 1)
                + b"\x10source_timestamp" + struct.pack("<q", time.time_ns())
                + b"\x0asource_gid" + b"\x10" + self.gid
            )
        self.session.put(data_key("request"), payload, **kw)

    def close(self):
        for t in self.declared:
            t.undeclare()
        for s in self.subs:
            s.undeclare()
        self.session.close()


def test_a_ros2_peer_sees_the_node_reads_its_topics_and_docks_the_robot(
    himha_bin, tmp_path, router
):
    sim = Sim(himha_bin, tmp_path, router)
    ros = None
    try:
        ros = RosPeer(router)
        sim.wait_state("the service", lambda s: s["mode"] == "Passive", timeout=30)

        # The graph as `ros2 node list` / `ros2 topic list` read it.
        toks = ros.himha_tokens()
        nodes = [t for t in toks if t[5] == "NN"]
        assert len(nodes) == 1 and len(nodes[0]) == 9, toks
        node = nodes[0]
        assert node[1] == str(DOMAIN) and node[3] == node[4] and node[6:] == ["%", "%", "himha"]
        entities = {(t[5], t[9].replace("%", "/")): t for t in toks if t[5] in ("MP", "MS")}
        for kind, which in [("MP", "imu"), ("MP", "velocity"), ("MP", "status"), ("MS", "request")]:
            topic, name = TOPICS[which]
            t = entities[(kind, topic)]
            assert len(t) == 13 and t[2:4] == node[2:4], t
            assert t[10:12] == [dds_name(name), rihs01(name)], t
            rel, dur, hist = t[12].split(":")[:3]
            assert (rel, dur, hist.split(",")[0]) == ("", "", ""), t[12]  # reliable, volatile, keep last
        imu_gid = gid("/".join(entities[("MP", "/quadruped/imu")]))
        twist_gid = gid("/".join(entities[("MP", "/quadruped/velocity")]))

        assert sim.cli("stand").returncode == 0
        sim.wait_state("the stand", lambda s: s["ramp_done"])
        assert sim.cli("walk", "--vx", "0", "--for", "0.2").returncode == 0
        sim.wait_state("Locomotion", lambda s: s["mode"] == "Locomotion")

        stop = threading.Event()

        def refresh():
            while not stop.is_set():
                ros.put_bool(True)
                time.sleep(0.1)

        t = threading.Thread(target=refresh, daemon=True)
        t.start()
        try:
            sim.wait_state("Docking", lambda s: s["mode"] == "Docking" and s["docking"])
            imus = ros.wait_count("imu", 40)
            twists = ros.wait_count("velocity", 40)
        finally:
            stop.set()
            t.join(timeout=5)
            assert not t.is_alive(), "the refresher is still in a put 5 s after its stop"

        for got, name, g in [
            (imus, "sensor_msgs/msg/Imu", imu_gid),
            (twists, "geometry_msgs/msg/TwistStamped", twist_gid),
        ]:
            seqs = []
            for raw, att in got:
                msg = TYPESTORE.deserialize_cdr(raw, name)
                assert bytes(TYPESTORE.serialize_cdr(msg, name)) == raw
                assert msg.header.frame_id == "quadruped_imu"
                seq, stamp_ns, sample_gid = parse_attachment(att)
                assert sample_gid == g
                assert abs(stamp_ns * 1e-9 - time.time()) < 30
                seqs.append(seq)
            assert seqs == list(range(1, len(seqs) + 1)), name

        ros.put_bool(False)
        sim.wait_state("Locomotion again", lambda s: s["mode"] == "Locomotion", timeout=5)
        for _ in range(2):
            ros.put_bool(True, att=None)
        ros.put_bool(True, att="old")
        time.sleep(0.5)
        sim.wait_state("still Locomotion", lambda s: s["mode"] == "Locomotion", timeout=1)
        t0 = time.monotonic()
        while True:
            raw, att = ros.messages("status")[-1]
            parse_attachment(att)
            st = json.loads(TYPESTORE.deserialize_cdr(raw, "std_msgs/msg/String").data)
            if st["requests_old_attachment"] == 1 or time.monotonic() - t0 > 3:
                break
            time.sleep(0.05)
        assert (st["requests_bad_attachment"], st["requests_old_attachment"]) == (2, 1), st
        assert st["mode"] == "Locomotion"
    finally:
        if ros is not None:
            ros.close()
        out, _ = sim.stop()
    assert "2 missing or malformed, 1 in the old labelled format" in out, out
