"""tools/render.py on a small recording written here: the frames show the recorded poses."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

# Offscreen rendering: MuJoCo picks its OpenGL when it is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "assets" / "aliengo" / "aliengo.xml"

# Both come with tools/requirements.txt; a missing one is a failed install, not a reason to skip.
import mujoco  # noqa: E402
from PIL import Image  # noqa: E402
from mcap.writer import Writer  # noqa: E402

RUN_TIMEOUT_S = 120


@pytest.fixture(scope="module")
def offscreen_gl():
    """An offscreen OpenGL context, or a failure that says what to install (never a skip)."""
    try:
        m = mujoco.MjModel.from_xml_path(str(MODEL))
        mujoco.Renderer(m, 32, 32).close()
    except Exception as e:  # the renderer raises several types, all with a message
        pytest.fail(
            f"offscreen rendering with MUJOCO_GL={os.environ.get('MUJOCO_GL')} failed: {e!r}; "
            "install libegl1 libegl-mesa0 libgl1-mesa-dri (Debian), as .ci/run does"
        )


def write_recording(path, poses):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema(name="himha.PlantTruth", encoding="jsonschema", data=b"{}")
        ch = w.register_channel(topic="/himha/truth", message_encoding="json", schema_id=schema)
        for k, (z, q) in enumerate(poses):
            msg = {"seq": k, "pos_m": [0.0, 0.0, z], "quat_wxyz": [1.0, 0.0, 0.0, 0.0], "q_rad": q}
            t = 1_000_000_000 + k * 500_000_000
            w.add_message(ch, log_time=t, data=json.dumps(msg).encode(), publish_time=t)
        w.finish()


def render(rec, scene, strip, width, height, frames=2):
    """tools/render.py's strip of `rec` on `scene`, as a user runs it (bounded)."""
    return subprocess.run(
        [sys.executable, str(ROOT / "tools" / "render.py"), str(rec), "--scene-xml", str(scene),
         "--strip", str(strip), "--frames", str(frames), "--width", str(width),
         "--height", str(height)],
        capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
    )


def test_a_strip_shows_each_recorded_pose(tmp_path, offscreen_gl):
    lying = (0.06, [-0.55, 1.15, -2.75, 0.55, 1.15, -2.75] * 2)
    standing = (0.36, [0.0, 0.8, -1.5] * 4)
    rec = tmp_path / "run.mcap"
    write_recording(rec, [lying, standing])
    strip = tmp_path / "strip.png"
    out = render(rec, MODEL, strip, 160, 120)
    assert out.returncode == 0, out.stderr
    assert str(strip) in out.stdout
    img = np.asarray(Image.open(strip).convert("L"), dtype=float)
    assert img.shape == (120, 320)
    left, right = img[:, :160], img[:, 160:]
    # Two different poses, two different pictures.
    assert np.abs(left - right).mean() > 1.0


def test_a_recording_without_truth_is_refused(tmp_path):
    rec = tmp_path / "empty.mcap"
    write_recording(rec, [])
    out = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "render.py"), str(rec), "--scene-xml", str(MODEL),
         "--strip", str(tmp_path / "x.png")],
        capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
    )
    assert out.returncode != 0
    assert "no /himha/truth messages" in out.stderr


def write_docking_recording(path, uav_heights):
    """A standing robot and the quadrotor at these heights above it, one frame each."""
    standing = [0.0, 0.8, -1.5] * 4
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        s1 = w.register_schema(name="himha.PlantTruth", encoding="jsonschema", data=b"{}")
        s2 = w.register_schema(name="himha.UavTruth", encoding="jsonschema", data=b"{}")
        robot = w.register_channel(topic="/himha/truth", message_encoding="json", schema_id=s1)
        uav = w.register_channel(topic="/himha/uav_truth", message_encoding="json", schema_id=s2)
        for k, h in enumerate(uav_heights):
            t = 1_000_000_000 + k * 500_000_000
            r = {"seq": k, "pos_m": [0.0, 0.0, 0.36], "quat_wxyz": [1.0, 0.0, 0.0, 0.0],
                 "q_rad": standing}
            u = {"pos_m": [0.0, 0.0, 0.42 + h], "quat_wxyz": [1.0, 0.0, 0.0, 0.0],
                 "plate_pos_m": [0.0, 0.0, 0.42]}
            w.add_message(robot, log_time=t, data=json.dumps(r).encode(), publish_time=t)
            w.add_message(uav, log_time=t, data=json.dumps(u).encode(), publish_time=t)
        w.finish()


def test_a_docking_run_draws_the_uav_where_it_was(tmp_path, offscreen_gl, himha):
    scene = tmp_path / "flat_uav.xml"
    made = subprocess.run([str(himha), "scene", "flat", "--uav",
                           "0,0", "--out", str(scene)], capture_output=True, text=True,
                          timeout=RUN_TIMEOUT_S)
    assert made.returncode == 0, made.stderr
    rec = tmp_path / "dock.mcap"
    # The same robot pose twice; only the UAV differs: high above, then on the plate.
    write_docking_recording(rec, [0.8, 0.1])
    strip = tmp_path / "strip.png"
    out = render(rec, scene, strip, 320, 240)
    assert out.returncode == 0, out.stderr
    img = np.asarray(Image.open(strip).convert("L"), dtype=float)
    first, second = img[40:, :320], img[40:, 320:]
    assert np.abs(first - second).mean() > 0.5, "the UAV's two heights look the same"
    # The robot alone (the scene without the UAV) warns that the UAV is left out.
    plain = render(rec, MODEL, tmp_path / "plain.png", 160, 120)
    assert plain.returncode == 0, plain.stderr
    assert "the scene no UAV" in plain.stderr
