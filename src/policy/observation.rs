//! The one-step observation and the newest-first history, exactly as HIMLoco trained them:
//!
//! | index  | term                                  | scale              |
//! |--------|---------------------------------------|--------------------|
//! | 0..3   | command (vx, vy, yaw rate)            | (2.0, 2.0, 0.25)   |
//! | 3..6   | gyroscope                             | 0.25               |
//! | 6..9   | projected gravity                     | 1                  |
//! | 9..21  | joint position − default (policy order)| 1.0               |
//! | 21..33 | joint velocity (policy order)         | 0.05               |
//! | 33..45 | last action (policy order)            | 1                  |
//! | 45     | D, the docking signal (HIM-HA only)   | 1                  |
//!
//! The history holds the CURRENT step at 0..N and the oldest at the end.

use crate::config::{HistoryStart, ObsScales};
use crate::robot::joints::{JointMap, Policy, Sdk};

/// One-step observation size without the docking signal (plain HIMLoco).
pub const OBS_DIM_HIMLOCO: usize = 45;
/// One-step observation size with the docking signal (HIM-HA).
pub const OBS_DIM_HIMHA: usize = 46;

/// What the observation builder needs from one robot state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObsInput {
    pub quaternion_wxyz: [f32; 4],
    pub gyroscope_radps: [f32; 3],
    pub q_rad: Sdk<f32>,
    pub dq_radps: Sdk<f32>,
}

/// The unit vector of world "down" in the body frame, from a (w, x, y, z) quaternion:
/// g = Rᵀ (0, 0, −1). Level gives (0, 0, −1); nose down by θ gives gx = +sin θ.
pub fn projected_gravity(q_wxyz: [f32; 4]) -> [f32; 3] {
    let [w, x, y, z] = q_wxyz;
    [
        2.0 * (w * y - x * z),
        -2.0 * (w * x + y * z),
        1.0 - 2.0 * (w * w + z * z),
    ]
}

/// Builds one-step observations and keeps the history. Allocates only in `new`.
#[derive(Debug, Clone)]
pub struct ObservationBuilder {
    obs_dim: usize,
    history_len: usize,
    with_docking: bool,
    scales: ObsScales,
    clip_obs: f32,
    map: JointMap,
    default_pose: Policy<f32>,
    start: HistoryStart,
    history: Vec<f32>,
    last_action: Policy<f32>,
    empty: bool,
}

impl ObservationBuilder {
    /// `obs_dim` must be 45 (no D) or 46 (with D); the policy contract checks that first.
    pub fn new(
        obs_dim: usize,
        history_len: usize,
        scales: ObsScales,
        clip_obs: f32,
        map: JointMap,
        default_pose: Policy<f32>,
        start: HistoryStart,
    ) -> ObservationBuilder {
        assert!(
            obs_dim == OBS_DIM_HIMLOCO || obs_dim == OBS_DIM_HIMHA,
            "observation size {obs_dim} is neither 45 nor 46"
        );
        ObservationBuilder {
            obs_dim,
            history_len,
            with_docking: obs_dim == OBS_DIM_HIMHA,
            scales,
            clip_obs,
            map,
            default_pose,
            start,
            history: vec![0.0; obs_dim * history_len],
            last_action: Policy::default(),
            empty: true,
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn history_len(&self) -> usize {
        self.history_len
    }

    /// True if the observation carries the docking signal D.
    pub fn with_docking(&self) -> bool {
        self.with_docking
    }

    /// Forgets everything: the next push starts a fresh history, last action zero.
    pub fn reset(&mut self) {
        self.history.fill(0.0);
        self.last_action = Policy::default();
        self.empty = true;
    }

    /// The action just applied (raw network output after clipping), for the next step.
    pub fn set_last_action(&mut self, action: &Policy<f32>) {
        self.last_action = *action;
    }

    /// Appends the observation of this step and returns the whole history, newest first.
    pub fn push(&mut self, input: &ObsInput, command: [f32; 3], docking: bool) -> &[f32] {
        let n = self.obs_dim;
        // Shift older steps back by one slot; the oldest falls off the end.
        self.history.copy_within(0..n * (self.history_len - 1), n);
        let clip = self.clip_obs;
        let q = self.map.to_policy(&input.q_rad);
        let dq = self.map.to_policy(&input.dq_radps);
        let gravity = projected_gravity(input.quaternion_wxyz);
        let s = &self.scales;
        let obs = &mut self.history[..n];
        for k in 0..3 {
            obs[k] = command[k] * s.command[k];
            obs[3 + k] = input.gyroscope_radps[k] * s.ang_vel;
            obs[6 + k] = gravity[k];
        }
        for j in 0..12 {
            obs[9 + j] = (q.0[j] - self.default_pose.0[j]) * s.dof_pos;
            obs[21 + j] = dq.0[j] * s.dof_vel;
            obs[33 + j] = self.last_action.0[j];
        }
        if self.with_docking {
            obs[45] = if docking { 1.0 } else { 0.0 };
        }
        for v in obs.iter_mut() {
            *v = v.clamp(-clip, clip);
        }
        if self.empty && self.start == HistoryStart::First {
            for k in 1..self.history_len {
                self.history.copy_within(0..n, k * n);
            }
        }
        self.empty = false;
        &self.history
    }

    /// The history as it stands, newest first.
    pub fn history(&self) -> &[f32] {
        &self.history
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gravity_checks_from_the_contract() {
        assert_eq!(projected_gravity([1.0, 0.0, 0.0, 0.0]), [0.0, 0.0, -1.0]);
        let t: f32 = 0.3;
        // Rotation +θ about body y (nose down).
        let g = projected_gravity([(t / 2.0).cos(), 0.0, (t / 2.0).sin(), 0.0]);
        assert!((g[0] - t.sin()).abs() < 1e-6 && (g[2] + t.cos()).abs() < 1e-6);
    }
}
