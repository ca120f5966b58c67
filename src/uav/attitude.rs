//! From the force a position law asks for to four rotor commands: the thrust along the body's
//! z axis and the attitude that points it there (tilt limited, yaw as asked), a geometric
//! attitude law on SO(3) (`τ = −K_R e_R − K_ω e_ω + ω × J ω`), and the Iris mixer (thrust and
//! three torques to four rotor thrusts, then to rotor-speed commands).

use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector3, Vector4};
use serde::Serialize;

use crate::plant::uav as iris;

/// The attitude law's gains and limits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AttitudeGains {
    /// N m / rad about body x, y, z.
    pub k_r: [f64; 3],
    /// N m / (rad/s).
    pub k_w: [f64; 3],
    /// The largest tilt the position laws may ask for, rad.
    pub max_tilt_rad: f64,
}

/// The attitude and collective thrust that produce `force_world_n` with heading `yaw_rad`.
/// A force tilted past `max_tilt_rad` keeps its vertical part and loses horizontal part;
/// a force pointing down gives zero thrust, level.
pub fn attitude_for_force(
    force_world_n: [f64; 3],
    yaw_rad: f64,
    max_tilt_rad: f64,
    current: &UnitQuaternion<f64>,
) -> (UnitQuaternion<f64>, f64) {
    let mut f = Vector3::from(force_world_n);
    if f.z <= 1e-6 {
        return (UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad), 0.0);
    }
    let horizontal = (f.x * f.x + f.y * f.y).sqrt();
    let limit = f.z * max_tilt_rad.tan();
    if horizontal > limit {
        f.x *= limit / horizontal;
        f.y *= limit / horizontal;
    }
    let b3 = f.normalize();
    let heading = Vector3::new(yaw_rad.cos(), yaw_rad.sin(), 0.0);
    let b2 = b3.cross(&heading).normalize();
    let b1 = b2.cross(&b3);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[b1, b2, b3]));
    let q = UnitQuaternion::from_rotation_matrix(&r);
    // The thrust the body can give along its current z axis toward f.
    let thrust = f.dot(&(current * Vector3::z())).max(0.0);
    (q, thrust)
}

/// `τ = −K_R e_R − K_ω ω + ω × J ω` with `e_R = ½ vee(R_dᵀ R − Rᵀ R_d)` (desired rate zero).
pub fn attitude_torque(
    g: &AttitudeGains,
    desired: &UnitQuaternion<f64>,
    current: &UnitQuaternion<f64>,
    omega_body_radps: [f64; 3],
) -> [f64; 3] {
    let rd = desired.to_rotation_matrix().into_inner();
    let r = current.to_rotation_matrix().into_inner();
    let m = rd.transpose() * r - r.transpose() * rd;
    let e_r = 0.5 * Vector3::new(m[(2, 1)], m[(0, 2)], m[(1, 0)]);
    let w = Vector3::from(omega_body_radps);
    let j = Vector3::from(iris::INERTIA_KGM2);
    let jw = Vector3::new(j.x * w.x, j.y * w.y, j.z * w.z);
    let gyro = w.cross(&jw);
    std::array::from_fn(|i| -g.k_r[i] * e_r[i] - g.k_w[i] * w[i] + gyro[i])
}

/// The Iris mixer: rotor thrusts (PX4 motor order) from collective thrust and body torques.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mixer {
    inverse: Matrix4<f64>,
}

impl Default for Mixer {
    fn default() -> Mixer {
        Mixer::new()
    }
}

impl Mixer {
    pub fn new() -> Mixer {
        // Rows: thrust, τx = Σ y_i T_i, τy = −Σ x_i T_i, τz = −Σ spin_i c T_i.
        let mut a = Matrix4::zeros();
        for i in 0..4 {
            let [x, y] = iris::ROTOR_XY_M[i];
            a[(0, i)] = 1.0;
            a[(1, i)] = y;
            a[(2, i)] = -x;
            a[(3, i)] = -iris::ROTOR_SPIN[i] * iris::MOMENT_CONSTANT_M;
        }
        Mixer {
            // The Iris layout is full rank; a failure here is a wrong constant, found by tests.
            inverse: a.try_inverse().unwrap_or_else(Matrix4::zeros),
        }
    }

    /// Rotor thrusts for `thrust_n` and `torque_nm`, each clamped to [0, max]. When the
    /// thrust leaves no room for the yaw torque the yaw is given up first (it is the weakest
    /// axis and the least urgent).
    pub fn thrusts(&self, thrust_n: f64, torque_nm: [f64; 3]) -> [f64; 4] {
        let max = iris::max_thrust_n();
        let solve = |tz: f64| {
            let t = self.inverse * Vector4::new(thrust_n, torque_nm[0], torque_nm[1], tz);
            [t[0], t[1], t[2], t[3]]
        };
        let mut t = solve(torque_nm[2]);
        if t.iter().any(|v| *v < 0.0 || *v > max) {
            t = solve(0.0);
        }
        t.map(|v| v.clamp(0.0, max))
    }

    /// Rotor-speed commands (fractions of the largest speed) for the thrusts.
    pub fn commands(&self, thrust_n: f64, torque_nm: [f64; 3]) -> [f64; 4] {
        self.thrusts(thrust_n, torque_nm)
            .map(iris::command_for_thrust)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mixer_inverts_the_plants_wrench() {
        let mixer = Mixer::new();
        let (thrust, torque) = (16.0, [0.3, -0.2, 0.05]);
        let t = mixer.thrusts(thrust, torque);
        let rotors = iris::Rotors {
            speed_radps: t.map(|f| (f / iris::MOTOR_CONSTANT).sqrt()),
        };
        let w = iris::wrench(&rotors, &UnitQuaternion::identity(), [0.0; 3]);
        assert!((w.force_n[2] - thrust).abs() < 1e-9, "{w:?}");
        for (got, want) in w.torque_nm.iter().zip(torque) {
            assert!((got - want).abs() < 1e-9, "{w:?}");
        }
        // Hover: four equal thrusts.
        let h = mixer.thrusts(4.0 * iris::hover_thrust_n(), [0.0; 3]);
        assert!(h.iter().all(|v| (v - iris::hover_thrust_n()).abs() < 1e-9));
    }

    #[test]
    fn force_to_attitude_tilts_toward_the_force_within_the_limit() {
        let level = UnitQuaternion::identity();
        // 1 N forward at 15 N up: pitch forward by atan(1/15), thrust the projection on z.
        let (q, thrust) = attitude_for_force([1.0, 0.0, 15.0], 0.0, 0.5, &level);
        let (roll, pitch, yaw) = q.euler_angles();
        assert!((pitch - (1.0f64 / 15.0).atan()).abs() < 1e-9, "{pitch}");
        assert!(roll.abs() < 1e-9 && yaw.abs() < 1e-9);
        assert!((thrust - 15.0).abs() < 1e-9);
        // Too much sideways force: the tilt stops at the limit.
        let (q, _) = attitude_for_force([0.0, 20.0, 10.0], 0.3, 0.5, &level);
        let tilt = (q * Vector3::z()).z.acos();
        assert!((tilt - 0.5).abs() < 1e-9, "{tilt}");
        // The heading lies in the body's x-z plane.
        let heading = Vector3::new(0.3f64.cos(), 0.3f64.sin(), 0.0);
        assert!((q * Vector3::y()).dot(&heading).abs() < 1e-9);
        assert_eq!(
            attitude_for_force([1.0, 0.0, -1.0], 0.0, 0.5, &level).1,
            0.0
        );
    }

    #[test]
    fn the_attitude_law_by_hand() {
        let g = AttitudeGains {
            k_r: [10.0, 10.0, 3.0],
            k_w: [1.0, 1.0, 0.5],
            max_tilt_rad: 0.5,
        };
        // Rolled by 0.1 rad, wanting level: e_R = (sin 0.1, 0, 0), torque −10 sin 0.1.
        let cur = UnitQuaternion::from_euler_angles(0.1, 0.0, 0.0);
        let t = attitude_torque(&g, &UnitQuaternion::identity(), &cur, [0.0, 0.2, 0.0]);
        assert!((t[0] + 10.0 * 0.1f64.sin()).abs() < 1e-9, "{t:?}");
        assert!((t[1] + 0.2).abs() < 1e-9, "{t:?}");
        assert!(t[2].abs() < 1e-9);
    }
}
