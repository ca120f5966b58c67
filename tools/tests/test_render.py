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


def test_a_strip_shows_each_recorded_pose(tmp_path, offscreen_gl):
    lying = (0.06, [-0.55, 1.15, -2.75, 0.55, 1.15, -2.75] * 2)
    standing = (0.36, [0.0, 0.8, -1.5] * 4)
    rec = tmp_path / "run.mcap"
    write_recording(rec, [lying, standing])
    strip = tmp_path / "strip.png"
    out = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "render.py"), str(rec), "--scene-xml", str(MODEL),
         "--strip", str(strip), "--frames", "2", "--width", "160", "--height", "120"],
        capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
    )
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
