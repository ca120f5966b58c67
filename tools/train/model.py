"""The training model: the plant's Aliengo file (assets/aliengo/aliengo.xml) loaded, never copied,
with load-time additions only:

- timestep 0.005 s (policy at 50 Hz = 4 physics steps);
- actuators turned into PD servos: force = Kp (ctrl - q) - Kd dq, clipped at the model's torque
  limits (its ctrlrange), so ctrl is the joint target and MuJoCo closes the PD law on every
  physics step (implicitly in the damping term);
- extra sensors for rewards: foot positions and velocities, touch sensors on thighs, calves, trunk;
- optionally a height field terrain (class "terrain") replacing the floor plane's contacts;
- domain randomisation per model variant: friction, payload, centre of mass, Kp/Kd.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
import tomllib

import mujoco
import numpy as np

from .terrain import HeightMap

REPO_ROOT = Path(__file__).resolve().parents[2]
MODEL_PATH = REPO_ROOT / "assets" / "aliengo" / "aliengo.xml"

SDK_LEGS = ["FR", "FL", "RR", "RL"]
SDK_JOINTS = [f"{leg}_{j}" for leg in SDK_LEGS for j in ("hip", "thigh", "calf")]   # SDK order
# policy[i] = sdk[SDK_TO_POLICY[i]]; the permutation is its own inverse
SDK_TO_POLICY = np.array([3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8])
POLICY_TO_SDK = SDK_TO_POLICY
DEFAULT_POSE_POLICY = np.array([0.0, 0.8, -1.5] * 4)
DEFAULT_POSE_SDK = DEFAULT_POSE_POLICY[POLICY_TO_SDK]
KP, KD = 40.0, 2.0
DT = 0.005
DECIMATION = 4
# joint limits from the deployment configuration (config/aliengo.toml [joints], left legs; right
# hips mirrored), SDK order FR, FL, RR, RL: the SDK range, and where the deployment lets joint
# targets lie (`JointsConfig::target_limits_rad`: the SDK range, 2 x stop_margin_rad inside the
# mechanical stops). Training must clamp its targets the same way, or the policy learns to push
# calf targets to the SDK's -0.611 and the deployment cuts them off at -0.746.
CONFIG_PATH = REPO_ROOT / "config" / "aliengo.toml"


def _joint_limits_sdk():
    j = tomllib.loads(CONFIG_PATH.read_text())["joints"]
    m = 2 * j["stop_margin_rad"]
    sdk, target = [], []
    for part in ("hip", "thigh", "calf"):
        lo, hi = j[f"{part}_limits_rad"]
        mlo, mhi = j[f"mech_{part}_limits_rad"]
        sdk.append((lo, hi))
        target.append((max(lo, mlo + m), min(hi, mhi - m)))

    def legs(left):
        right = [(-left[0][1], -left[0][0])] + left[1:]
        return np.array(right + left + right + left)

    return legs(sdk), legs(target)


Q_LIMITS_SDK, TARGET_LIMITS_SDK = _joint_limits_sdk()


def _velocity_limits_sdk():
    """Joint speed limits (rad/s, SDK order), where the deployment's supervisor trips
    (config/aliengo.toml velocity_limit_radps, held joint_velocity_persist_ms)."""
    v = tomllib.loads(CONFIG_PATH.read_text())["joints"]["velocity_limit_radps"]
    return np.array([v["hip"], v["thigh"], v["calf"]] * 4)


DQ_LIMITS_SDK = _velocity_limits_sdk()


@dataclass
class SensorLayout:
    """Offsets of each sensor in sensordata."""
    adr: dict = field(default_factory=dict)

    def sl(self, name: str, dim: int) -> slice:
        a = self.adr[name]
        return slice(a, a + dim)


def build_spec(hmap: HeightMap | None = None, timestep: float = DT, boxes: np.ndarray | None = None) -> mujoco.MjSpec:
    """The Aliengo with its contact sites and sensors on the height field hmap (None: the model's
    floor), and static terrain boxes (rows x, y, z, half sizes; terrain.stair_boxes)."""
    spec = mujoco.MjSpec.from_file(str(MODEL_PATH))
    spec.option.timestep = timestep
    # Newton converges in 1-4 iterations here; a lower cap only bounds the worst case
    spec.option.iterations = 10
    spec.option.ls_iterations = 10
    for leg in SDK_LEGS:
        thigh = spec.body(f"{leg}_thigh")
        thigh.add_site(name=f"{leg}_thigh_touch", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                       size=[0.032, 0.105, 0.0], pos=[0, 0, -0.125])
        calf = spec.body(f"{leg}_calf")
        calf.add_site(name=f"{leg}_calf_touch", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                      size=[0.024, 0.075, 0.0], pos=[0, 0, -0.1])
    spec.body("trunk").add_site(name="trunk_touch", type=mujoco.mjtGeom.mjGEOM_BOX,
                                size=[0.34, 0.09, 0.075], pos=[0, 0, 0])
    for leg in SDK_LEGS:
        spec.add_sensor(name=f"{leg}_foot_pos", type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname=f"{leg}_foot")
    for leg in SDK_LEGS:
        spec.add_sensor(name=f"{leg}_foot_vel", type=mujoco.mjtSensor.mjSENS_FRAMELINVEL,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname=f"{leg}_foot")
    for leg in SDK_LEGS:
        spec.add_sensor(name=f"{leg}_thigh_touch", type=mujoco.mjtSensor.mjSENS_TOUCH,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname=f"{leg}_thigh_touch")
        spec.add_sensor(name=f"{leg}_calf_touch", type=mujoco.mjtSensor.mjSENS_TOUCH,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname=f"{leg}_calf_touch")
    spec.add_sensor(name="trunk_touch", type=mujoco.mjtSensor.mjSENS_TOUCH,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname="trunk_touch")
    if hmap is not None:
        h = hmap.heights
        hmin, hmax = float(h.min()), float(h.max())
        top = max(hmax - hmin, 1e-3)
        rx, ry = hmap.size_x / 2.0, hmap.size_y / 2.0
        hf = spec.add_hfield(name="terrain", size=[rx, ry, top, 0.5], nrow=h.shape[0], ncol=h.shape[1])
        hf.userdata = ((h - hmin) / top).astype(np.float32).reshape(-1)
        spec.worldbody.add_geom(default=spec.find_default("terrain"), name="terrain",
                                type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="terrain",
                                pos=[hmap.x0 + rx, hmap.y0 + ry, hmin], material="grid")
        floor = spec.geom("floor")
        floor.contype = 0
        floor.conaffinity = 0
        floor.pos = [0, 0, hmin - 1.0]
    for i, b in enumerate(() if boxes is None else boxes):
        spec.worldbody.add_geom(default=spec.find_default("terrain"), name=f"stair{i}",
                                type=mujoco.mjtGeom.mjGEOM_BOX, pos=b[:3], size=b[3:], material="grid")
    return spec


def set_hfield(model: mujoco.MjModel, hmap: HeightMap) -> None:
    h = hmap.heights
    hmin, hmax = float(h.min()), float(h.max())
    top = max(hmax - hmin, 1e-3)
    hid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_HFIELD, "terrain")
    adr = model.hfield_adr[hid]
    n = h.size
    # MuJoCo: hfield row 0 is at -y, column 0 at -x (row-major)
    model.hfield_data[adr:adr + n] = ((h - hmin) / top).astype(np.float32).reshape(-1)


def to_pd_servos(model: mujoco.MjModel, kp=KP, kd=KD) -> None:
    """Torque motors -> PD servos (ctrl = joint target), force-limited at the torque limits."""
    kp = np.broadcast_to(np.asarray(kp, dtype=float), (model.nu,))
    kd = np.broadcast_to(np.asarray(kd, dtype=float), (model.nu,))
    limits = model.actuator_ctrlrange.copy()
    model.actuator_gaintype[:] = mujoco.mjtGain.mjGAIN_FIXED
    model.actuator_biastype[:] = mujoco.mjtBias.mjBIAS_AFFINE
    model.actuator_gainprm[:, :] = 0.0
    model.actuator_gainprm[:, 0] = kp
    model.actuator_biasprm[:, :] = 0.0
    model.actuator_biasprm[:, 1] = -kp
    model.actuator_biasprm[:, 2] = -kd
    model.actuator_forcelimited[:] = 1
    model.actuator_forcerange[:] = limits
    model.actuator_ctrllimited[:] = 0


def torque_limits(model: mujoco.MjModel) -> np.ndarray:
    """Per actuator (SDK order) torque limit: the file's ctrlrange of the torque motors."""
    return np.abs(model.actuator_forcerange[:, 1]).copy() if model.actuator_forcelimited.all() \
        else np.abs(model.actuator_ctrlrange[:, 1]).copy()


def sensor_layout(model: mujoco.MjModel) -> SensorLayout:
    lay = SensorLayout()
    for i in range(model.nsensor):
        lay.adr[mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, i)] = int(model.sensor_adr[i])
    return lay


@dataclass
class Randomisation:
    friction: tuple = (0.2, 1.25)
    payload: tuple = (-1.0, 2.0)
    com: float = 0.05
    gain_scale: tuple = (0.9, 1.1)


def build_models(hmap: HeightMap | None, count: int, rng: np.random.Generator,
                 rand: Randomisation | None = None, timestep: float = DT, boxes: np.ndarray | None = None):
    """count model variants; variant 0 is nominal when rand is None. Returns (models, info) where
    info holds per-model friction, payload, com shift, kp, kd arrays (for the critic)."""
    spec = build_spec(hmap, timestep, boxes)
    base = spec.compile()
    trunk = mujoco.mj_name2id(base, mujoco.mjtObj.mjOBJ_BODY, "trunk")
    ground = [mujoco.mj_name2id(base, mujoco.mjtObj.mjOBJ_GEOM, "terrain" if hmap is not None else "floor")]
    ground += [mujoco.mj_name2id(base, mujoco.mjtObj.mjOBJ_GEOM, f"stair{i}") for i in range(0 if boxes is None else len(boxes))]
    models, info = [], {"friction": [], "payload": [], "com": [], "kp": [], "kd": []}
    for k in range(count):
        m = spec.compile() if k else base
        if hmap is not None:
            set_hfield(m, hmap)
        if rand is None:
            fr, pl, com, gs_p, gs_d = float(m.geom_friction[ground[0], 0]), 0.0, np.zeros(3), 1.0, 1.0
        else:
            fr = rng.uniform(*rand.friction)
            pl = rng.uniform(*rand.payload)
            com = rng.uniform(-rand.com, rand.com, 3)
            gs_p = rng.uniform(*rand.gain_scale, m.nu)
            gs_d = rng.uniform(*rand.gain_scale, m.nu)
        m.geom_friction[ground, 0] = fr
        m.body_mass[trunk] += pl
        m.body_ipos[trunk] += com
        to_pd_servos(m, KP * np.asarray(gs_p), KD * np.asarray(gs_d))
        models.append(m)
        info["friction"].append(fr)
        info["payload"].append(pl)
        info["com"].append(np.asarray(com))
        info["kp"].append(KP * np.broadcast_to(gs_p, (m.nu,)))
        info["kd"].append(KD * np.broadcast_to(gs_d, (m.nu,)))
    return models, {k: np.array(v) for k, v in info.items()}
