"""Render a recorded MuJoCo run offscreen: a strip of frames (PNG) and an animation (GIF).

The poses come from the recording's ground truth (`/himha/truth`: trunk position and
orientation, joint angles), the scene from `himha scene NAME` (the same model file the plant
uses, with the scene's terrain), so the pictures show what the plant simulated. A docking run's
recording (`himha sim --uav`) also has the quadrotor's (`/himha/uav_truth`): with a scene that
has it (`himha scene NAME --uav 0,0`) it is drawn too, the camera looks between the two, and
each frame says the UAV's height above the plate (m).

    cargo run --release -- scene flat --out /tmp/flat.xml
    MUJOCO_GL=egl python3 tools/render.py RECORDING.mcap --scene-xml /tmp/flat.xml \\
        --strip docs/img/sim_strip.png --frames 6 [--gif run.gif] [--from 0 --to 14]
    cargo run --release -- scene flat --uav 0,0 --out /tmp/flat_uav.xml   # a docking run

Needs the `mujoco==3.17.0` wheel, numpy, mcap and Pillow, and an OpenGL for offscreen
rendering: EGL with Mesa on a headless Debian machine
(`apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri`), or `MUJOCO_GL=osmesa` with
`libosmesa6`. Rendering is never needed to build, run or test himha.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from PIL import Image, ImageDraw, ImageFont  # noqa: E402

TRUTH_TOPIC = "/himha/truth"
UAV_TOPIC = "/himha/uav_truth"
UAV_JOINT = "uav_root"  # the quadrotor's free joint in `himha scene NAME --uav X,Y`
STATE_TOPIC = "/himha/state"
MODE_NAMES = {0: "Passive", 1: "StandUp", 2: "Locomotion", 3: "Docking", 4: "SitDown", 5: "Damping"}


def read_recording(path: str, with_uav: bool = False):
    """Truth samples (t, qpos), the mode at each state tick (t, mode) and, `with_uav`, the
    quadrotor's samples (t, pos, quat, plate_pos); t in s from the start."""
    truth, modes, uav = [], [], []
    t0 = None
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(
            topics=[TRUTH_TOPIC, STATE_TOPIC, UAV_TOPIC], log_time_order=True
        ):
            if t0 is None:
                t0 = message.log_time
            t = (message.log_time - t0) * 1e-9
            d = json.loads(message.data)
            if channel.topic == TRUTH_TOPIC:
                qpos = np.concatenate([d["pos_m"], d["quat_wxyz"], d["q_rad"]])
                truth.append((t, qpos))
            elif channel.topic == UAV_TOPIC:
                if with_uav:
                    uav.append((t, np.array(d["pos_m"]), np.array(d["quat_wxyz"]),
                                np.array(d["plate_pos_m"])))
            else:
                modes.append((t, d.get("mode_name") or MODE_NAMES.get(d.get("mode"), "?")))
    if not truth:
        sys.exit(f"{path}: no {TRUTH_TOPIC} messages (record a run of the MuJoCo plant)")
    return truth, modes, uav


def has_topic(path: str, topic: str) -> bool:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return summary is not None and any(c.topic == topic for c in summary.channels.values())


def mode_at(modes, t):
    name = ""
    for tm, m in modes:
        if tm > t:
            break
        name = m
    return name


def render(args):
    model = mujoco.MjModel.from_xml_path(args.scene_xml)
    data = mujoco.MjData(model)
    uav_joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, UAV_JOINT)
    truth, modes, uav = read_recording(args.recording, with_uav=uav_joint >= 0)
    if uav_joint < 0 and has_topic(args.recording, UAV_TOPIC):
        print(f"render.py: the recording has {UAV_TOPIC} but the scene no UAV "
              "(himha scene NAME --uav 0,0): the robot only", file=sys.stderr)
    uav_adr = int(model.jnt_qposadr[uav_joint]) if uav_joint >= 0 else None
    uav_times = np.array([u[0] for u in uav])
    times = np.array([t for t, _ in truth])
    start = args.from_s if args.from_s is not None else times[0]
    end = args.to_s if args.to_s is not None else times[-1]
    renderer = mujoco.Renderer(model, height=args.height, width=args.width)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.distance, cam.azimuth, cam.elevation = args.distance, args.azimuth, args.elevation
    try:
        font = ImageFont.truetype(
            os.path.join(os.path.dirname(__file__), "..", "assets", "fonts", "DejaVuSans.ttf"), 22
        )
    except OSError:
        font = ImageFont.load_default()

    def frame(t):
        k = int(np.clip(np.searchsorted(times, t), 0, len(truth) - 1))
        data.qpos[: len(truth[k][1])] = truth[k][1]
        above = None
        if uav_adr is not None and len(uav):
            j = int(np.clip(np.searchsorted(uav_times, times[k]), 0, len(uav) - 1))
            _, pos, quat, plate = uav[j]
            data.qpos[uav_adr : uav_adr + 3] = pos
            data.qpos[uav_adr + 3 : uav_adr + 7] = quat
            above = pos[2] - plate[2]
        mujoco.mj_forward(model, data)
        cam.lookat[:] = data.qpos[:3]
        cam.lookat[2] = max(cam.lookat[2] - 0.1, 0.15 + data.qpos[2] - 0.4)
        if above is not None:
            # Between the robot and the UAV, so both stay in the picture.
            cam.lookat[:] = 0.5 * (cam.lookat + data.qpos[uav_adr : uav_adr + 3])
        renderer.update_scene(data, camera=cam)
        # A directional light's shadow map speckles the large floor at this resolution.
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = args.shadows
        img = Image.fromarray(renderer.render())
        draw = ImageDraw.Draw(img)
        label = f"{times[k]:5.1f} s  {mode_at(modes, times[k])}"
        if above is not None:
            label += f"  UAV {above:+.2f} m"
        draw.rectangle([0, 0, args.width, 36], fill=(255, 255, 255))
        draw.text((10, 5), label, fill=(20, 20, 20), font=font)
        return img

    written = []
    if args.strip:
        picks = ([float(x) for x in args.at.split(",")] if args.at
                 else np.linspace(start, end, args.frames))
        imgs = [frame(t) for t in picks]
        cols = min(args.columns or len(imgs), len(imgs))
        rows = (len(imgs) + cols - 1) // cols
        strip = Image.new("RGB", (cols * args.width, rows * args.height), "white")
        for i, img in enumerate(imgs):
            strip.paste(img, ((i % cols) * args.width, (i // cols) * args.height))
        strip.save(args.strip)
        written.append(args.strip)
    if args.gif:
        n = max(2, int((end - start) * args.fps))
        imgs = [frame(t) for t in np.linspace(start, end, n)]
        imgs[0].save(args.gif, save_all=True, append_images=imgs[1:], duration=int(1000 / args.fps), loop=0)
        written.append(args.gif)
    renderer.close()
    for w in written:
        print(w)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recording", help="an MCAP file made by `himha record` of a MuJoCo run")
    p.add_argument("--scene-xml", required=True, help="the scene, from `himha scene NAME --out FILE`")
    p.add_argument("--strip", help="write a strip of --frames frames here (PNG)")
    p.add_argument("--gif", help="write an animation here (GIF)")
    p.add_argument("--frames", type=int, default=6)
    p.add_argument("--columns", type=int, default=0, help="frames per row of the strip (0 = all)")
    p.add_argument("--at", help="the strip's frames at these times instead (s, comma-separated)")
    p.add_argument("--fps", type=float, default=10.0)
    p.add_argument("--from", dest="from_s", type=float, help="start, s into the recording")
    p.add_argument("--to", dest="to_s", type=float, help="end, s into the recording")
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--distance", type=float, default=1.7)
    p.add_argument("--azimuth", type=float, default=135.0)
    p.add_argument("--elevation", type=float, default=-18.0)
    p.add_argument("--shadows", action="store_true", help="draw shadows (speckled on large floors)")
    args = p.parse_args(argv)
    if not (args.strip or args.gif):
        p.error("give --strip FILE and/or --gif FILE")
    try:
        render(args)
    except mujoco.FatalError as e:  # no OpenGL
        sys.exit(
            f"render.py: {e}\nOffscreen rendering needs EGL: apt-get install -y libegl1 libegl-mesa0 "
            "libgl1-mesa-dri (or MUJOCO_GL=osmesa with libosmesa6)"
        )


if __name__ == "__main__":
    main()
