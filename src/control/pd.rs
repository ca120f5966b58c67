//! From the network's actions to joint targets and torques (the Aliengo task):
//! `q_target = q_default + action_scale · action`, clamped to the target limits (the SDK range,
//! kept away from the mechanical stops), then either host-side PD
//! `tau = Kp (q_target − q) − Kd dq` clamped to the torque limits, or targets and gains handed
//! to the motor drivers, with each target kept close enough to the measured position that
//! `Kp |q_target − q| + Kd |dq|` stays within the torque limit.

use crate::config::JointsConfig;
use crate::robot::joints::{JointMap, Policy, Sdk};
use crate::robot::wire::NUM_JOINTS;

/// Per-joint limits in SDK order, precomputed from the configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    /// Where targets may lie (`JointsConfig::target_limits_rad`).
    pub q_min_rad: Sdk<f32>,
    pub q_max_rad: Sdk<f32>,
    pub tau_max_nm: Sdk<f32>,
    pub dq_max_radps: Sdk<f32>,
}

impl JointLimits {
    pub fn from_config(j: &JointsConfig) -> JointLimits {
        JointLimits {
            q_min_rad: Sdk(std::array::from_fn(|i| j.target_limits_rad(i)[0])),
            q_max_rad: Sdk(std::array::from_fn(|i| j.target_limits_rad(i)[1])),
            tau_max_nm: Sdk(j.torque_limit_nm.sdk_array()),
            dq_max_radps: Sdk(j.velocity_limit_radps.sdk_array()),
        }
    }

    pub fn clamp_q(&self, q: &Sdk<f32>) -> Sdk<f32> {
        Sdk(std::array::from_fn(|i| {
            q.0[i].clamp(self.q_min_rad.0[i], self.q_max_rad.0[i])
        }))
    }

    pub fn clamp_tau(&self, tau: &Sdk<f32>) -> Sdk<f32> {
        Sdk(std::array::from_fn(|i| {
            tau.0[i].clamp(-self.tau_max_nm.0[i], self.tau_max_nm.0[i])
        }))
    }
}

/// Joint targets (SDK order) for a clipped action (policy order).
pub fn targets_from_actions(
    actions: &Policy<f32>,
    default_pose: &Policy<f32>,
    action_scale: f32,
    map: &JointMap,
    limits: &JointLimits,
) -> Sdk<f32> {
    let q: Policy<f32> = Policy(std::array::from_fn(|j| {
        default_pose.0[j] + action_scale * actions.0[j]
    }));
    limits.clamp_q(&map.to_sdk(&q))
}

/// Motor-side PD targets: each `q_target` moved toward the measured `q` just enough that
/// `tau_ff + Kp (q_target − q)` stays within the joint's torque limit with `Kd |dq|` to spare
/// (`tau_ff` within the limits). When damping and feed-forward alone reach the limit, the
/// target is the measured position.
pub fn torque_limited_targets(
    q_target: &Sdk<f32>,
    q: &Sdk<f32>,
    dq: &Sdk<f32>,
    kp: f32,
    kd: f32,
    tau_ff: &Sdk<f32>,
    limits: &JointLimits,
) -> Sdk<f32> {
    if kp <= 0.0 {
        return *q_target;
    }
    Sdk(std::array::from_fn(|i| {
        let spare = limits.tau_max_nm.0[i] - kd * dq.0[i].abs();
        let above = (spare - tau_ff.0[i]).max(0.0) / kp;
        let below = (spare + tau_ff.0[i]).max(0.0) / kp;
        q_target.0[i].clamp(q.0[i] - below, q.0[i] + above)
    }))
}

/// Host-side PD torques (SDK order), clamped to the torque limits.
pub fn pd_torques(
    q_target: &Sdk<f32>,
    q: &Sdk<f32>,
    dq: &Sdk<f32>,
    kp: f32,
    kd: f32,
    limits: &JointLimits,
) -> Sdk<f32> {
    let tau: [f32; NUM_JOINTS] =
        std::array::from_fn(|i| kp * (q_target.0[i] - q.0[i]) - kd * dq.0[i]);
    limits.clamp_tau(&Sdk(tau))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_maps_through_the_permutation_and_the_limits() {
        let j = JointsConfig::default();
        let limits = JointLimits::from_config(&j);
        let map = JointMap::default();
        let default = map.to_policy(&Sdk(j.default_pose_rad.sdk_array()));
        let mut a = Policy([0.0; 12]);
        a.0[1] = 0.4; // FL thigh in policy order
        a.0[5] = -100.0; // FR calf, far beyond its limit
        let q = targets_from_actions(&a, &default, 0.5, &map, &limits);
        assert!(
            (q.0[4] - 1.0).abs() < 1e-6,
            "FL thigh is SDK index 4: {:?}",
            q.0
        );
        assert!(
            (q.0[2] + 2.675).abs() < 1e-6,
            "FR calf clamped 0.1 rad inside its stop: {}",
            q.0[2]
        );
        assert_eq!(q.0[1], 0.8);
    }

    #[test]
    fn targets_stay_inside_the_mechanical_stops() {
        let limits = JointLimits::from_config(&JointsConfig::default());
        // The calf's SDK upper limit (-0.611) is beyond its stop (-0.646): targets end at -0.746.
        assert!((limits.q_max_rad.0[2] + 0.746).abs() < 1e-6);
        assert!((limits.q_min_rad.0[2] + 2.675).abs() < 1e-6);
        assert_eq!(
            limits.q_max_rad.0[1], 3.927,
            "thigh: the SDK limit is the tighter one"
        );
        assert_eq!(
            [limits.q_min_rad.0[0], limits.q_max_rad.0[0]],
            [-1.047, 0.873]
        );
    }

    #[test]
    fn motor_side_targets_cannot_ask_for_more_than_the_torque_limit() {
        let limits = JointLimits::from_config(&JointsConfig::default());
        let q = Sdk([0.0; 12]);
        let mut dq = Sdk([0.0; 12]);
        dq.0[1] = 5.0; // 3 x 5 = 15 N·m of damping on FR thigh
        let far = Sdk([2.0; 12]);
        let none = Sdk([0.0; 12]);
        let t = torque_limited_targets(&far, &q, &dq, 80.0, 3.0, &none, &limits);
        for i in 0..12 {
            let asked = 80.0 * (t.0[i] - q.0[i]).abs() + 3.0 * dq.0[i].abs();
            assert!(asked <= limits.tau_max_nm.0[i] + 1e-4, "joint {i}: {asked}");
        }
        assert!((t.0[0] - 35.278 / 80.0).abs() < 1e-6);
        assert!((t.0[1] - (35.278 - 15.0) / 80.0).abs() < 1e-6);
        let near = Sdk([0.1; 12]);
        assert_eq!(
            torque_limited_targets(&near, &q, &dq, 80.0, 3.0, &none, &limits).0[0],
            0.1
        );
        dq.0[0] = 100.0;
        let t = torque_limited_targets(&far, &q, &dq, 80.0, 3.0, &none, &limits);
        assert_eq!(t.0[0], 0.0, "damping alone saturates: target = measured");
    }

    #[test]
    fn feed_forward_leaves_the_pd_only_what_remains_of_the_torque_limit() {
        let limits = JointLimits::from_config(&JointsConfig::default());
        let (q, dq) = (Sdk([0.0; 12]), Sdk([0.0; 12]));
        let tau_ff = Sdk([10.0; 12]);
        let up = torque_limited_targets(&Sdk([2.0; 12]), &q, &dq, 80.0, 3.0, &tau_ff, &limits);
        let down = torque_limited_targets(&Sdk([-2.0; 12]), &q, &dq, 80.0, 3.0, &tau_ff, &limits);
        for i in 0..12 {
            let max = limits.tau_max_nm.0[i];
            assert!((10.0 + 80.0 * up.0[i] - max).abs() < 1e-4, "joint {i} up");
            assert!(
                (10.0 + 80.0 * down.0[i] + max).abs() < 1e-4,
                "joint {i} down"
            );
        }
    }

    #[test]
    fn pd_is_clamped_to_torque_limits() {
        let limits = JointLimits::from_config(&JointsConfig::default());
        let tau = pd_torques(
            &Sdk([1.0; 12]),
            &Sdk([0.0; 12]),
            &Sdk([0.5; 12]),
            40.0,
            2.0,
            &limits,
        );
        assert_eq!(tau.0[0], 35.278);
        let tau = pd_torques(
            &Sdk([0.1; 12]),
            &Sdk([0.0; 12]),
            &Sdk([0.5; 12]),
            40.0,
            2.0,
            &limits,
        );
        assert!((tau.0[0] - 3.0).abs() < 1e-5);
    }
}
