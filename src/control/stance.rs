//! The static load of standing: the joint torques that carry the robot's weight on its four
//! feet, for the measured joint angles and the IMU's attitude. Added as feed-forward to the
//! stand-up PD, they let the stiff stand hold the pose rather than sag off it: on a 15° incline
//! the rear legs carry about twice the front legs' load, and PD alone (Kp 80) lets the trunk
//! pitch about 17° more than the ground while the front feet lift.
//!
//! The four foot forces are the least-squares (minimum-norm) forces that balance gravity's
//! force and its moment about the centre of mass; the PD takes up whatever the true,
//! statically indeterminate split differs by.

use nalgebra::{SMatrix, SVector, UnitQuaternion, Vector3};

use crate::robot::joints::Sdk;
use crate::robot::kinematics;

const GRAVITY_MPS2: f32 = 9.81;

/// The robot's mass and centre of mass, as the stance load sees them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stance {
    pub mass_kg: f32,
    /// Centre of mass in the trunk frame.
    pub com_m: [f32; 3],
}

impl Stance {
    /// Joint torques (SDK order) that carry the weight with all four feet on the ground, or
    /// `None` when the attitude is not a rotation or the feet cannot balance it (all in a line).
    pub fn torques(&self, q_rad: &Sdk<f32>, quaternion_wxyz: [f32; 4]) -> Option<Sdk<f32>> {
        let [w, x, y, z] = quaternion_wxyz;
        let attitude = nalgebra::Quaternion::new(w, x, y, z);
        // NaN fails this too.
        if attitude.norm().partial_cmp(&0.5) != Some(std::cmp::Ordering::Greater) {
            return None;
        }
        let attitude = UnitQuaternion::from_quaternion(attitude);
        // The ground pushes up against gravity: total force = -m g, in the trunk frame.
        let down_trunk = attitude.inverse_transform_vector(&-Vector3::z());
        let com = Vector3::from(self.com_m);
        let mut a = SMatrix::<f32, 6, 12>::zeros();
        let mut jacobians = [nalgebra::Matrix3::<f32>::zeros(); 4];
        for (leg, jacobian) in jacobians.iter_mut().enumerate() {
            let q = [q_rad.0[3 * leg], q_rad.0[3 * leg + 1], q_rad.0[3 * leg + 2]];
            let (foot, j) = kinematics::foot(leg, q);
            *jacobian = j;
            let arm = foot - com;
            a.fixed_view_mut::<3, 3>(0, 3 * leg)
                .copy_from(&nalgebra::Matrix3::identity());
            a.fixed_view_mut::<3, 3>(3, 3 * leg)
                .copy_from(&arm.cross_matrix());
        }
        let mut b = SVector::<f32, 6>::zeros();
        b.fixed_rows_mut::<3>(0)
            .copy_from(&(-self.mass_kg * GRAVITY_MPS2 * down_trunk));
        let forces = a.transpose() * (a * a.transpose()).try_inverse()? * b;
        // The motors hold the foot against the ground's push: tau = -J^T F.
        let mut tau = Sdk([0.0; 12]);
        for (leg, jacobian) in jacobians.iter().enumerate() {
            let f = forces.fixed_rows::<3>(3 * leg);
            let t = -(jacobian.transpose() * f);
            tau.0[3 * leg..3 * leg + 3].copy_from_slice(t.as_slice());
        }
        tau.0.iter().all(|t| t.is_finite()).then_some(tau)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::kinematics::side_sign;

    const ALIENGO: Stance = Stance {
        mass_kg: 24.9,
        com_m: [0.0, 0.0, -0.015],
    };
    const POSE: [f32; 12] = [
        0.0, 0.8, -1.5, 0.0, 0.8, -1.5, 0.0, 0.8, -1.5, 0.0, 0.8, -1.5,
    ];
    const LEVEL: [f32; 4] = [1.0, 0.0, 0.0, 0.0];

    fn nose_up(deg: f32) -> [f32; 4] {
        // Trunk pitched nose up by `deg`: a rotation of -deg about y.
        let h = -deg.to_radians() / 2.0;
        [h.cos(), 0.0, h.sin(), 0.0]
    }

    #[test]
    fn level_stance_shares_the_weight_and_bends_no_hip() {
        let tau = ALIENGO.torques(&Sdk(POSE), LEVEL).unwrap();
        for leg in 0..4 {
            let [hip, thigh, calf] = [tau.0[3 * leg], tau.0[3 * leg + 1], tau.0[3 * leg + 2]];
            // The ground would fold the knee further (calf angle more negative): the calf
            // pushes back, positive; the thigh barely works (the foot is under the hip); the
            // hips hold the moment of feet that stand outward of them, right legs mirrored.
            assert!(calf > 5.0 && calf < 15.0, "{leg}: calf {calf}");
            assert!(thigh.abs() < 3.0, "{leg}: thigh {thigh}");
            assert!(
                hip * side_sign(leg) < -2.0 && hip.abs() < 8.0,
                "{leg}: hip {hip}"
            );
        }
    }

    #[test]
    fn on_an_incline_the_downhill_legs_carry_more() {
        // Facing uphill, nose up: the rear legs are downhill.
        let tau = ALIENGO.torques(&Sdk(POSE), nose_up(15.0)).unwrap();
        let (front_calf, rear_calf) = (tau.0[2], tau.0[8]);
        assert!(
            rear_calf > 1.3 * front_calf,
            "front {front_calf}, rear {rear_calf}"
        );
    }

    #[test]
    fn no_attitude_no_torque() {
        assert!(ALIENGO.torques(&Sdk(POSE), [0.0; 4]).is_none());
        assert!(ALIENGO.torques(&Sdk(POSE), [f32::NAN; 4]).is_none());
    }
}
