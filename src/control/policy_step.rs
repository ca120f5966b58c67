//! One policy step, shared by the robot loop and `himha replay` so both run the same pipeline:
//! observation -> network -> clipped action -> joint targets, velocity estimate in m/s.

use crate::config::Config;
use crate::control::pd::{JointLimits, targets_from_actions};
use crate::policy::contract::PolicyContract;
use crate::policy::observation::{ObsInput, ObservationBuilder};
pub use crate::policy::{InferError, PolicyEngine};
use crate::robot::joints::{JointMap, Policy, Sdk};

/// The result of the latest policy step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PolicyStepOut {
    /// The action applied (clipped), policy order.
    pub actions: Policy<f32>,
    /// The body-frame velocity estimate, m/s.
    pub est_vel_mps: [f32; 3],
    /// Joint targets, SDK order, clamped to the joint limits.
    pub q_target: Sdk<f32>,
    /// Policy steps run since the last reset.
    pub steps: u64,
}

/// Observation builder + network + action mapping.
pub struct PolicyRunner<E> {
    engine: E,
    contract: PolicyContract,
    obs: ObservationBuilder,
    map: JointMap,
    limits: JointLimits,
    raw_actions: [f32; 12],
    raw_vel: [f32; 3],
    out: PolicyStepOut,
    /// `policy.docking_signal`: false holds D at 0.
    docking_signal: bool,
}

impl<E: PolicyEngine> PolicyRunner<E> {
    pub fn new(engine: E, contract: PolicyContract, cfg: &Config) -> PolicyRunner<E> {
        let map = cfg.joints.map();
        let obs = ObservationBuilder::new(
            contract.obs_dim,
            contract.history_len,
            contract.obs_scales.clone(),
            contract.clip_obs,
            map,
            contract.default_pose,
            cfg.policy.history_start,
        );
        PolicyRunner {
            engine,
            obs,
            map,
            limits: JointLimits::from_config(&cfg.joints),
            raw_actions: [0.0; 12],
            raw_vel: [0.0; 3],
            out: PolicyStepOut {
                q_target: map.to_sdk(&contract.default_pose),
                ..PolicyStepOut::default()
            },
            contract,
            docking_signal: cfg.policy.docking_signal,
        }
    }

    pub fn contract(&self) -> &PolicyContract {
        &self.contract
    }

    /// Starts over: zero history, zero last action, targets at the default pose.
    pub fn reset(&mut self) {
        self.obs.reset();
        self.out = PolicyStepOut {
            q_target: self.map.to_sdk(&self.contract.default_pose),
            ..PolicyStepOut::default()
        };
    }

    /// The network input of the latest step (newest first).
    pub fn obs_history(&self) -> &[f32] {
        self.obs.history()
    }

    pub fn last(&self) -> &PolicyStepOut {
        &self.out
    }

    /// Runs one step (`docking`: the robot docks; D is 1 unless `policy.docking_signal` is
    /// off). On error nothing of the previous result changes.
    pub fn step(
        &mut self,
        input: &ObsInput,
        command: [f32; 3],
        docking: bool,
    ) -> Result<&PolicyStepOut, InferError> {
        let history = self
            .obs
            .push(input, command, docking && self.docking_signal);
        self.engine
            .infer(history, &mut self.raw_actions, &mut self.raw_vel)?;
        if !self
            .raw_actions
            .iter()
            .chain(&self.raw_vel)
            .all(|v| v.is_finite())
        {
            return Err(InferError::NonFinite);
        }
        let clip = self.contract.clip_actions;
        let actions = Policy(self.raw_actions.map(|a| a.clamp(-clip, clip)));
        self.obs.set_last_action(&actions);
        self.out = PolicyStepOut {
            actions,
            est_vel_mps: self.raw_vel.map(|v| v / self.contract.est_vel_scale),
            q_target: targets_from_actions(
                &actions,
                &self.contract.default_pose,
                self.contract.action_scale,
                &self.map,
                &self.limits,
            ),
            steps: self.out.steps + 1,
        };
        Ok(&self.out)
    }
}
