"""tools/uav_plot.py: the Safety Period's windowed terms against hand values, and a figure from a
small docking recording written here."""

import json
import sys

import numpy as np
import pytest
from mcap.writer import Writer
from rosbags import typesys

from conftest import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "tools"))
import uav_plot  # noqa: E402

IMU_DEF = """std_msgs/Header header
geometry_msgs/Quaternion orientation
float64[9] orientation_covariance
geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance
geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""


def test_the_windowed_mean_is_the_mean_over_the_last_window():
    t = np.arange(0.0, 3.001, 0.01)
    x = np.where(t < 1.5, 0.0, 1.0)
    m = uav_plot.windowed_mean(t, x, 1.0)
    assert m[np.searchsorted(t, 1.4)] == pytest.approx(0.0)
    assert m[np.searchsorted(t, 2.0)] == pytest.approx(0.5, abs=0.01)
    assert m[-1] == pytest.approx(1.0)
    # Before a whole window has passed: the mean over what there is.
    assert uav_plot.windowed_mean(t, np.full_like(t, 2.0), 1.0)[50] == pytest.approx(2.0)


def imu_cdr(wz):
    ts = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)
    Imu = ts.types["sensor_msgs/msg/Imu"]
    H, T = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    Q, V = ts.types["geometry_msgs/msg/Quaternion"], ts.types["geometry_msgs/msg/Vector3"]
    z9 = np.zeros(9)
    m = Imu(header=H(stamp=T(sec=0, nanosec=0), frame_id="trunk"),
            orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=z9,
            angular_velocity=V(x=0.0, y=0.0, z=wz), angular_velocity_covariance=z9,
            linear_acceleration=V(x=0.0, y=0.0, z=9.81), linear_acceleration_covariance=z9)
    return bytes(ts.serialize_cdr(m, "sensor_msgs/msg/Imu"))


def write(path, n=400, rate_hz=100.0):
    """A UAV that hovers 0.8 m above the plate, 0.3 m to its side, then lands on it; the robot
    rolls 0.1 rad and turns at 0.2 rad/s, D = 1 from the middle."""
    imu = imu_cdr(0.2)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        s_json = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
        s_imu = w.register_schema(name="sensor_msgs/msg/Imu", encoding="ros2msg",
                                  data=IMU_DEF.encode())
        c_uav = w.register_channel("/himha/uav_truth", "json", s_json)
        c_state = w.register_channel("/himha/state", "json", s_json)
        c_imu = w.register_channel("/himha/imu", "cdr", s_imu)
        for k in range(n):
            t = 1_000_000_000 + int(k * 1e9 / rate_hz)
            z = 0.42 + (0.8 if k < n // 2 else 0.1)
            u = {"pos_m": [0.3 if k < n // 2 else 0.0, 0.0, z if k > 10 else 0.0],
                 "plate_pos_m": [0.0, 0.0, 0.42]}
            s = {"docking": int(k >= n // 2), "rpy_rad": [0.1, 0.0, 0.0]}
            w.add_message(c_uav, log_time=t, data=json.dumps(u).encode(), publish_time=t)
            w.add_message(c_state, log_time=t, data=json.dumps(s).encode(), publish_time=t)
            w.add_message(c_imu, log_time=t, data=imu, publish_time=t)
        w.finish()


def test_a_recorded_docking_run_gives_its_terms_and_a_figure(tmp_path):
    rec = tmp_path / "run.mcap"
    write(rec)
    sr = uav_plot.series(uav_plot.read(rec))
    k = np.searchsorted(sr["t"], sr["t"][0] + 1.5)
    assert sr["height_m"][k] == pytest.approx(0.8)
    assert sr["horizontal_m"][k] == pytest.approx(0.3)
    # 0.3 m from the set point, a whole window in: the RMS is 0.3 m.
    assert sr["tracking_term_m"][k] == pytest.approx(0.3, abs=1e-6)
    # |ω| 0.2 + |roll| 0.1 + |pitch| 0.
    assert np.nanmax(np.abs(sr["platform_term"][50:] - 0.3)) < 1e-6
    assert sr["takeoff_t"] == pytest.approx(sr["t"][11])
    summary = tmp_path / "run.json"
    summary.write_text(json.dumps({"uav": {"controller": "nftsmc-bf", "seed": 1,
                                           "outcome": "landed", "touchdown_s": 1.9,
                                           "phase_start_s": {"tracking": 0.5,
                                                             "landing": 1.5}}}))
    out = tmp_path / "fig.png"
    assert uav_plot.main([str(rec), "--summary", str(summary), "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000


def test_a_summary_without_a_uav_section_is_refused(tmp_path):
    rec = tmp_path / "run.mcap"
    write(rec, n=20)
    summary = tmp_path / "run.json"
    summary.write_text("{}")
    with pytest.raises(SystemExit, match="no uav section"):
        uav_plot.main([str(rec), "--summary", str(summary), "--out", str(tmp_path / "f.png")])
