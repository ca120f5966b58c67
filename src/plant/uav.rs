//! A quadrotor in the MuJoCo world beside the Aliengo: a PX4 Iris as a free body (mass,
//! inertia, rotor layout, thrust and moment constants, rotor drag from PX4-SITL's `iris` model),
//! first-order rotor-speed lag with the Iris' up and down time constants, and a 24 x 24 cm
//! landing gear that touches the ground and the robot's plate.
//!
//! The rotors are not MuJoCo actuators: their speeds are integrated here every physics step
//! (MuJoCo's `filter` dynamics has one time constant, the Iris two), and thrust, rotor drag,
//! yaw reaction and body drag reach the body as one applied wrench (`xfrc_applied`, world
//! frame, at the centre of mass). The robot's joints, actuators and keyframes keep their
//! indices: the UAV is the last body, its 7 qpos follow the robot's 19.
//!
//! Motor commands are rotor-speed fractions in [0, 1] (0 = stopped, 1 = 1100 rad/s), as an ESC
//! setpoint; thrust grows with the square of the speed.

use std::fmt::Write as _;

use nalgebra::{UnitQuaternion, Vector3};

/// Mass of the Iris: its 1.5 kg base link plus the IMU, rotor and GPS links (PX4-SITL `iris`), kg.
pub const MASS_KG: f64 = 1.545;
/// Principal inertia (PX4-SITL `iris` base link), kg m².
pub const INERTIA_KGM2: [f64; 3] = [0.029125, 0.029125, 0.055225];
/// Rotor positions in the body frame (x forward, y left), m, in PX4's motor order:
/// front right, rear left, front left, rear right.
pub const ROTOR_XY_M: [[f64; 2]; 4] = [[0.13, -0.22], [-0.13, 0.20], [0.13, 0.22], [-0.13, -0.20]];
/// Spin direction seen from above: +1 counter-clockwise (motors 0 and 1), −1 clockwise.
/// A counter-clockwise rotor pushes the body clockwise (yaw torque −moment constant × thrust).
pub const ROTOR_SPIN: [f64; 4] = [1.0, 1.0, -1.0, -1.0];
/// Thrust = this × ω², N/(rad/s)².
pub const MOTOR_CONSTANT: f64 = 5.84e-6;
/// Yaw reaction torque = this × thrust, m.
pub const MOMENT_CONSTANT_M: f64 = 0.06;
pub const MAX_ROTOR_SPEED_RADPS: f64 = 1100.0;
/// Rotor-speed time constants, speeding up and slowing down, s.
pub const MOTOR_TAU_UP_S: f64 = 0.0125;
pub const MOTOR_TAU_DOWN_S: f64 = 0.025;
/// Rotor drag: each rotor resists the air speed across its disc with this × ω, N/(m/s)/(rad/s).
pub const ROTOR_DRAG: f64 = 1.75e-4;
/// Body drag area (drag coefficient × frontal area of a 44 cm frame), m²; air 1.2 kg/m³.
pub const BODY_DRAG_AREA_M2: f64 = 0.05;
const AIR_DENSITY_KGPM3: f64 = 1.2;
pub const GRAVITY_MPS2: f64 = 9.81;
/// Landing gear: foot spheres at the corners of a square this wide, their centres this far
/// below the centre of mass.
pub const GEAR_SPAN_M: f64 = 0.24;
pub const GEAR_DROP_M: f64 = 0.10;
pub const FOOT_RADIUS_M: f64 = 0.012;
/// The centre of mass above a flat surface the gear stands on.
pub const REST_HEIGHT_M: f64 = GEAR_DROP_M + FOOT_RADIUS_M;
/// A rotor command older than this (s) stops the rotors, as an ESC whose signal is lost.
pub const COMMAND_TIMEOUT_S: f64 = 0.25;

/// The largest thrust of one rotor, N.
pub fn max_thrust_n() -> f64 {
    MOTOR_CONSTANT * MAX_ROTOR_SPEED_RADPS * MAX_ROTOR_SPEED_RADPS
}

/// The thrust per rotor that holds the UAV still, N.
pub fn hover_thrust_n() -> f64 {
    MASS_KG * GRAVITY_MPS2 / 4.0
}

/// The rotor command (speed fraction) that gives `thrust_n` on one rotor.
pub fn command_for_thrust(thrust_n: f64) -> f64 {
    ((thrust_n.max(0.0) / MOTOR_CONSTANT).sqrt() / MAX_ROTOR_SPEED_RADPS).clamp(0.0, 1.0)
}

/// The four rotors' speeds, each following its command with a first-order lag.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Rotors {
    pub speed_radps: [f64; 4],
}

impl Rotors {
    /// Rotors already turning at `thrust_n` each (a UAV that starts in the air).
    pub fn at_thrust(thrust_n: f64) -> Rotors {
        Rotors {
            speed_radps: [command_for_thrust(thrust_n) * MAX_ROTOR_SPEED_RADPS; 4],
        }
    }

    /// Advances by `dt_s` toward `cmd` (speed fractions, clamped to [0, 1]); the exact
    /// solution of the first-order lag over the step, so any step size is stable.
    pub fn step(&mut self, cmd: [f64; 4], dt_s: f64) {
        for (w, c) in self.speed_radps.iter_mut().zip(cmd) {
            let target = c.clamp(0.0, 1.0) * MAX_ROTOR_SPEED_RADPS;
            let tau = if target > *w {
                MOTOR_TAU_UP_S
            } else {
                MOTOR_TAU_DOWN_S
            };
            *w = target + (*w - target) * (-dt_s / tau).exp();
        }
    }

    pub fn thrust_n(&self) -> [f64; 4] {
        self.speed_radps.map(|w| MOTOR_CONSTANT * w * w)
    }
}

/// The force and torque on the UAV, world frame, at its centre of mass.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wrench {
    pub force_n: [f64; 3],
    pub torque_nm: [f64; 3],
}

/// What the rotors and the air do to a UAV at attitude `q` moving at `vel_world_mps`.
pub fn wrench(rotors: &Rotors, q: &UnitQuaternion<f64>, vel_world_mps: [f64; 3]) -> Wrench {
    let thrust = rotors.thrust_n();
    let v_world = Vector3::from(vel_world_mps);
    let v_body = q.inverse() * v_world;
    let mut f_body = Vector3::new(0.0, 0.0, thrust.iter().sum());
    // Rotor drag acts against the air speed in the rotor plane (body x-y).
    let speed_sum: f64 = rotors.speed_radps.iter().sum();
    f_body.x -= ROTOR_DRAG * speed_sum * v_body.x;
    f_body.y -= ROTOR_DRAG * speed_sum * v_body.y;
    let mut tau_body = Vector3::zeros();
    for i in 0..4 {
        let r = Vector3::new(ROTOR_XY_M[i][0], ROTOR_XY_M[i][1], 0.0);
        tau_body += r.cross(&Vector3::new(0.0, 0.0, thrust[i]));
        tau_body.z -= ROTOR_SPIN[i] * MOMENT_CONSTANT_M * thrust[i];
    }
    let body_drag = -0.5 * AIR_DENSITY_KGPM3 * BODY_DRAG_AREA_M2 * v_world.norm() * v_world;
    let f = q * f_body + body_drag;
    let tau = q * tau_body;
    Wrench {
        force_n: [f.x, f.y, f.z],
        torque_nm: [tau.x, tau.y, tau.z],
    }
}

/// Where the UAV starts: standing on the ground at (x, y) with yaw `yaw_rad`, `ground_z_m`
/// being the ground height there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UavStart {
    pub x_m: f64,
    pub y_m: f64,
    pub ground_z_m: f64,
    pub yaw_rad: f64,
}

impl UavStart {
    /// `X,Y` or `X,Y,YAW_DEG` (m, m, degrees) on `scene`'s ground.
    pub fn parse(spec: &str, scene: &crate::plant::Scene) -> Result<UavStart, String> {
        let v: Vec<f64> = spec
            .split(',')
            .map(|p| p.trim().parse::<f64>().ok().filter(|x| x.is_finite()))
            .collect::<Option<_>>()
            .ok_or_else(|| format!("UAV start {spec:?}: expected X,Y or X,Y,YAW_DEG"))?;
        match v[..] {
            [x_m, y_m] | [x_m, y_m, _] => Ok(UavStart {
                x_m,
                y_m,
                ground_z_m: scene.ground_height_m(x_m),
                yaw_rad: v.get(2).copied().unwrap_or(0.0).to_radians(),
            }),
            _ => Err(format!("UAV start {spec:?}: expected X,Y or X,Y,YAW_DEG")),
        }
    }

    /// The free joint's 7 qpos: position, then quaternion (w, x, y, z).
    pub fn qpos(&self) -> [f64; 7] {
        let h = self.yaw_rad / 2.0;
        [
            self.x_m,
            self.y_m,
            self.ground_z_m + REST_HEIGHT_M,
            h.cos(),
            0.0,
            0.0,
            h.sin(),
        ]
    }
}

/// Names in the model.
pub const BODY: &str = "uav";
pub const JOINT: &str = "uav_root";
pub const FEET: [&str; 4] = ["uav_foot_fr", "uav_foot_rl", "uav_foot_fl", "uav_foot_rr"];
pub const FRAME_GEOM: &str = "uav_frame";

/// The UAV's body, MJCF, to go inside `<worldbody>` after the robot. The geoms collide with
/// everything (contype 1 for the terrain, conaffinity 1 for the robot's geoms, which are
/// contype 1 / conaffinity 0); the feet's friction equals the plate's, so neither decides alone.
pub fn body_mjcf(start: &UavStart) -> String {
    let q = start.qpos();
    let mut out = String::new();
    let _ = writeln!(
        out,
        r#"    <body name="{BODY}" pos="{:.4} {:.4} {:.4}" quat="{:.6} 0 0 {:.6}">"#,
        q[0], q[1], q[2], q[3], q[6]
    );
    let _ = writeln!(out, r#"      <freejoint name="{JOINT}"/>"#);
    let [ixx, iyy, izz] = INERTIA_KGM2;
    let _ = writeln!(
        out,
        r#"      <inertial pos="0 0 0" mass="{MASS_KG}" diaginertia="{ixx} {iyy} {izz}"/>"#
    );
    let solid = r#"contype="1" conaffinity="1" condim="3" friction="0.8 0.02 0.01" density="0""#;
    let _ = writeln!(
        out,
        r#"      <geom name="{FRAME_GEOM}" type="box" size="0.07 0.05 0.03" {solid} rgba="0.15 0.15 0.18 1"/>"#
    );
    let h = GEAR_SPAN_M / 2.0;
    // Feet in motor order's corners: front right, rear left, front left, rear right.
    let corners = [[h, -h], [-h, h], [h, h], [-h, -h]];
    for (name, [x, y]) in FEET.iter().zip(corners) {
        let _ = writeln!(
            out,
            r#"      <geom name="{name}" type="sphere" size="{FOOT_RADIUS_M}" pos="{x} {y} {:.3}" {solid} rgba="0.3 0.3 0.3 1"/>"#,
            -GEAR_DROP_M
        );
        let _ = writeln!(
            out,
            r#"      <geom type="capsule" fromto="{:.3} {:.3} -0.02 {x} {y} {:.3}" size="0.005" contype="0" conaffinity="0" density="0" group="1" rgba="0.3 0.3 0.3 1"/>"#,
            x * 0.4,
            y * 0.4,
            -GEAR_DROP_M
        );
    }
    for (i, [x, y]) in ROTOR_XY_M.iter().enumerate() {
        let _ = writeln!(
            out,
            r#"      <geom type="capsule" fromto="0 0 0 {x} {y} 0" size="0.008" contype="0" conaffinity="0" density="0" group="1" rgba="0.15 0.15 0.18 1"/>"#
        );
        let _ = writeln!(
            out,
            r#"      <site name="uav_rotor{i}" pos="{x} {y} 0.03" type="cylinder" size="0.128 0.002" rgba="0.6 0.6 0.65 0.3"/>"#
        );
    }
    let _ = writeln!(
        out,
        r#"      <site name="uav_camera" pos="0 0 -0.035" size="0.01" rgba="1 0 0 1"/>"#
    );
    let _ = writeln!(out, "    </body>");
    out
}

/// Adds the UAV to a scene's XML: its body at the end of the world body, and its 7 qpos at the
/// end of every keyframe's qpos (keyframes must cover every joint).
pub fn add_to_xml(xml: &str, start: &UavStart) -> Result<String, String> {
    let at = xml
        .rfind("</worldbody>")
        .ok_or("the model file has no </worldbody>")?;
    let mut out = String::with_capacity(xml.len() + 4096);
    out.push_str(&xml[..at]);
    out.push_str("    <!-- the UAV (PX4 Iris facts) -->\n");
    out.push_str(&body_mjcf(start));
    out.push_str("  ");
    let rest = &xml[at..];
    let extra: String = start.qpos().iter().map(|v| format!(" {v:.6}")).collect();
    let mut tail = String::with_capacity(rest.len() + 256);
    let mut cursor = 0;
    // Every qpos attribute of a <key> element (the only ones after </worldbody> that carry it).
    while let Some(k) = rest[cursor..].find("<key ") {
        let key_at = cursor + k;
        let end = key_at
            + rest[key_at..]
                .find('>')
                .ok_or("an unclosed <key> element")?;
        let element = &rest[key_at..end];
        tail.push_str(&rest[cursor..key_at]);
        match element.find("qpos=\"") {
            Some(q) => {
                let value_at = q + "qpos=\"".len();
                let close = value_at
                    + element[value_at..]
                        .find('"')
                        .ok_or("an unclosed qpos attribute")?;
                tail.push_str(&element[..close]);
                tail.push_str(&extra);
                tail.push_str(&element[close..]);
            }
            None => tail.push_str(element),
        }
        cursor = end;
    }
    tail.push_str(&rest[cursor..]);
    out.push_str(&tail);
    Ok(out)
}

/// What a UAV foot or its frame touches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Touch {
    #[default]
    Nothing,
    Plate,
    Ground,
    /// Any part of the robot but the plate (trunk, legs).
    Robot,
}

/// The plant's ground truth of the UAV and of the plate it lands on.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct UavTruth {
    /// Simulated time, s.
    pub time_s: f64,
    pub pos_m: [f64; 3],
    pub quat_wxyz: [f64; 4],
    pub vel_world_mps: [f64; 3],
    pub ang_vel_body_radps: [f64; 3],
    pub rotor_speed_radps: [f64; 4],
    /// The last rotor command the plant applied (speed fractions).
    pub command: [f64; 4],
    /// What each foot touches (motor order's corners: FR, RL, FL, RR), and the frame.
    pub feet: [Touch; 4],
    pub frame: Touch,
    /// The plate's top-surface centre, world frame, its orientation (the trunk's) and the
    /// velocity of that point.
    pub plate_pos_m: [f64; 3],
    pub plate_quat_wxyz: [f64; 4],
    pub plate_vel_mps: [f64; 3],
}

impl UavTruth {
    /// Each foot's centre, world frame.
    pub fn feet_m(&self) -> [[f64; 3]; 4] {
        let q = quat(self.quat_wxyz);
        let h = GEAR_SPAN_M / 2.0;
        let corners = [[h, -h], [-h, h], [h, h], [-h, -h]];
        corners.map(|[x, y]| {
            let p = Vector3::from(self.pos_m) + q * Vector3::new(x, y, -GEAR_DROP_M);
            [p.x, p.y, p.z]
        })
    }

    /// A point, world frame, in the plate's frame (x forward, y left, z up from its top).
    pub fn in_plate_frame(&self, p: [f64; 3]) -> [f64; 3] {
        let r = quat(self.plate_quat_wxyz).inverse()
            * (Vector3::from(p) - Vector3::from(self.plate_pos_m));
        [r.x, r.y, r.z]
    }

    /// The plate's tilt from level, rad.
    pub fn plate_tilt_rad(&self) -> f64 {
        let up = quat(self.plate_quat_wxyz) * Vector3::z();
        up.z.clamp(-1.0, 1.0).acos()
    }
}

pub fn quat(wxyz: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        wxyz[0], wxyz[1], wxyz[2], wxyz[3],
    ))
}

/// Half the plate's size (50 x 40 cm) and its top above the trunk origin, as in the model.
pub const PLATE_HALF_M: [f64; 2] = [0.25, 0.20];
pub const PLATE_TOP_M: f64 = 0.062;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_iris_lifts_187_percent_of_its_weight_and_hovers_at_73_percent_speed() {
        assert!((max_thrust_n() - 7.0664).abs() < 1e-3, "{}", max_thrust_n());
        let ratio = 4.0 * max_thrust_n() / (MASS_KG * GRAVITY_MPS2);
        assert!((ratio - 1.865).abs() < 0.005, "{ratio}");
        let u = command_for_thrust(hover_thrust_n());
        // sqrt(3.789 / 5.84e-6) = 805.5 rad/s of 1100.
        assert!((u - 0.7323).abs() < 1e-3, "{u}");
    }

    #[test]
    fn level_hover_thrust_balances_the_weight_with_no_torque() {
        let r = Rotors::at_thrust(hover_thrust_n());
        let w = wrench(&r, &UnitQuaternion::identity(), [0.0; 3]);
        assert!(
            (w.force_n[2] - MASS_KG * GRAVITY_MPS2).abs() < 1e-9,
            "{w:?}"
        );
        assert!(w.force_n[0].abs() < 1e-12 && w.force_n[1].abs() < 1e-12);
        assert!(w.torque_nm.iter().all(|t| t.abs() < 1e-12), "{w:?}");
    }

    #[test]
    fn rotor_pairs_roll_pitch_and_yaw_the_body_the_right_way() {
        let level = UnitQuaternion::identity();
        let mut r = Rotors::at_thrust(hover_thrust_n());
        // Left rotors (FL = 2, RL = 1) faster: roll right, i.e. positive torque about x.
        r.speed_radps[1] += 50.0;
        r.speed_radps[2] += 50.0;
        assert!(wrench(&r, &level, [0.0; 3]).torque_nm[0] > 0.1);
        let mut r = Rotors::at_thrust(hover_thrust_n());
        // Rear rotors faster: nose down, positive torque about y.
        r.speed_radps[1] += 50.0;
        r.speed_radps[3] += 50.0;
        assert!(wrench(&r, &level, [0.0; 3]).torque_nm[1] > 0.1);
        let mut r = Rotors::at_thrust(hover_thrust_n());
        // Clockwise rotors (2, 3) faster: their reaction turns the body counter-clockwise.
        r.speed_radps[2] += 20.0;
        r.speed_radps[3] += 20.0;
        let w = wrench(&r, &level, [0.0; 3]);
        let t2 = MOTOR_CONSTANT * (r.speed_radps[2]).powi(2);
        let t0 = MOTOR_CONSTANT * (r.speed_radps[0]).powi(2);
        assert!((w.torque_nm[2] - 2.0 * MOMENT_CONSTANT_M * (t2 - t0)).abs() < 1e-9);
        assert!(w.torque_nm[2] > 0.0);
    }

    #[test]
    fn the_rotors_follow_a_step_with_the_iris_time_constants() {
        let mut r = Rotors::default();
        let dt = 0.0005;
        // Up: 63.2 % of the step after 12.5 ms.
        for _ in 0..(MOTOR_TAU_UP_S / dt).round() as usize {
            r.step([1.0; 4], dt);
        }
        let frac = r.speed_radps[0] / MAX_ROTOR_SPEED_RADPS;
        assert!((frac - (1.0 - (-1.0f64).exp())).abs() < 1e-9, "{frac}");
        // Down from full: 36.8 % left after 25 ms.
        let mut r = Rotors::at_thrust(max_thrust_n());
        for _ in 0..(MOTOR_TAU_DOWN_S / dt).round() as usize {
            r.step([0.0; 4], dt);
        }
        let frac = r.speed_radps[0] / MAX_ROTOR_SPEED_RADPS;
        assert!((frac - (-1.0f64).exp()).abs() < 1e-9, "{frac}");
    }

    #[test]
    fn drag_opposes_motion() {
        let r = Rotors::at_thrust(hover_thrust_n());
        let w = wrench(&r, &UnitQuaternion::identity(), [1.0, 0.0, 0.0]);
        // Rotor drag 1.75e-4 x 4 x 805.5 = 0.564 N s/m, body drag 0.03 N at 1 m/s.
        assert!((w.force_n[0] + 0.564 + 0.03).abs() < 0.002, "{w:?}");
    }

    #[test]
    fn keyframes_grow_by_the_uavs_seven_qpos() {
        let xml = "<mujoco><worldbody></worldbody><keyframe>\n<key name=\"a\" qpos=\"1 2\"/>\n<key name=\"b\" qpos=\"3\" ctrl=\"0\"/></keyframe></mujoco>";
        let s = UavStart {
            x_m: -1.0,
            y_m: 0.5,
            ground_z_m: 0.0,
            yaw_rad: 0.0,
        };
        let out = add_to_xml(xml, &s).unwrap();
        assert!(
            out.contains(
                "qpos=\"1 2 -1.000000 0.500000 0.112000 1.000000 0.000000 0.000000 0.000000\""
            ),
            "{out}"
        );
        assert!(out.contains("qpos=\"3 -1.000000"), "{out}");
        assert!(out.contains("<freejoint name=\"uav_root\"/>"));
        assert!(out.find("name=\"uav\"").unwrap() < out.find("</worldbody>").unwrap());
    }
}
