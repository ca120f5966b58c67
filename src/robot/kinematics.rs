//! Leg kinematics of the Aliengo from its published geometry (trunk frame: x forward, y left,
//! z up): where a foot is for given joint angles, and the leg's Jacobian. Legs in SDK order
//! (FR, FL, RR, RL), joints (hip, thigh, calf); the hip turns about x, thigh and calf about y.

use nalgebra::{Matrix3, Vector3};

/// Hip (abduction) joints at (±HIP_X_M, ±HIP_Y_M, 0).
pub const HIP_X_M: f32 = 0.2407;
pub const HIP_Y_M: f32 = 0.051;
/// Thigh joint offset from the hip joint, outward.
pub const THIGH_OFFSET_Y_M: f32 = 0.0868;
pub const THIGH_LENGTH_M: f32 = 0.25;
pub const CALF_LENGTH_M: f32 = 0.25;
/// The foot sphere's radius: the ground touches it this far below the foot's centre.
pub const FOOT_RADIUS_M: f32 = 0.0265;

/// +1 for the front legs, −1 for the rear (SDK leg index 0..4).
pub fn fore_sign(leg: usize) -> f32 {
    if leg < 2 { 1.0 } else { -1.0 }
}

/// +1 for the left legs, −1 for the right (SDK leg index 0..4).
pub fn side_sign(leg: usize) -> f32 {
    if leg % 2 == 1 { 1.0 } else { -1.0 }
}

/// The foot's centre in the trunk frame for joint angles `q = (hip, thigh, calf)` of SDK leg
/// `leg`, and the Jacobian d(foot)/d(q) (columns: hip, thigh, calf).
pub fn foot(leg: usize, q: [f32; 3]) -> (Vector3<f32>, Matrix3<f32>) {
    let [q_hip, q_thigh, q_calf] = q;
    let (s1, c1) = q_hip.sin_cos();
    let (s2, c2) = q_thigh.sin_cos();
    let (s23, c23) = (q_thigh + q_calf).sin_cos();
    // The foot relative to the hip joint, before the hip's rotation about x.
    let v = Vector3::new(
        -THIGH_LENGTH_M * s2 - CALF_LENGTH_M * s23,
        side_sign(leg) * THIGH_OFFSET_Y_M,
        -THIGH_LENGTH_M * c2 - CALF_LENGTH_M * c23,
    );
    let dv_thigh = Vector3::new(
        -THIGH_LENGTH_M * c2 - CALF_LENGTH_M * c23,
        0.0,
        THIGH_LENGTH_M * s2 + CALF_LENGTH_M * s23,
    );
    let dv_calf = Vector3::new(-CALF_LENGTH_M * c23, 0.0, CALF_LENGTH_M * s23);
    let rot_x = Matrix3::new(1.0, 0.0, 0.0, 0.0, c1, -s1, 0.0, s1, c1);
    let d_rot_x = Matrix3::new(0.0, 0.0, 0.0, 0.0, -s1, -c1, 0.0, c1, -s1);
    let hip = Vector3::new(fore_sign(leg) * HIP_X_M, side_sign(leg) * HIP_Y_M, 0.0);
    let jacobian = Matrix3::from_columns(&[d_rot_x * v, rot_x * dv_thigh, rot_x * dv_calf]);
    (hip + rot_x * v, jacobian)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_pose_puts_the_feet_under_the_hips_at_the_standing_height() {
        // Hip 0, thigh 0.8, calf -1.5: the robot facts give a base about 0.38 m high.
        for leg in 0..4 {
            let (p, _) = foot(leg, [0.0, 0.8, -1.5]);
            assert!(
                (p.x - fore_sign(leg) * HIP_X_M).abs() < 0.05,
                "{leg}: {p:?}"
            );
            assert!((p.y - side_sign(leg) * (HIP_Y_M + THIGH_OFFSET_Y_M)).abs() < 1e-6);
            let height = -p.z + FOOT_RADIUS_M;
            assert!((0.37..0.40).contains(&height), "{leg}: {height}");
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let q = [0.2, 0.9, -1.7];
        for leg in 0..4 {
            let (p, j) = foot(leg, q);
            for k in 0..3 {
                let mut dq = q;
                dq[k] += 1e-3;
                let numeric = (foot(leg, dq).0 - p) / 1e-3;
                assert!((numeric - j.column(k)).norm() < 2e-3, "{leg}/{k}");
            }
        }
    }
}
