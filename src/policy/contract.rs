//! The policy's contract: what a model declares about itself (shapes and the `himha.metadata`
//! JSON) checked against the robot configuration. Any contradiction refuses the model, naming
//! both values; nothing is silently taken from one side.

use serde::Deserialize;

use crate::config::{Config, ObsScales};
use crate::policy::observation::{OBS_DIM_HIMHA, OBS_DIM_HIMLOCO};
use crate::robot::joints::{Policy, Sdk};

/// The metadata key whose value is the deployment JSON.
pub const METADATA_KEY: &str = "himha.metadata";
pub const INPUT_NAME: &str = "obs_history";
pub const ACTIONS_NAME: &str = "actions";
pub const EST_VEL_NAME: &str = "est_vel";
pub const NUM_ACTIONS: usize = 12;
pub const EST_VEL_DIM: usize = 3;

/// The deployment parameters a model file may carry (all optional but the version).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PolicyMetadata {
    pub contract_version: u32,
    pub variant: Option<String>,
    pub obs_dim: Option<usize>,
    pub history_len: Option<usize>,
    pub history_order: Option<String>,
    pub joint_names: Option<Vec<String>>,
    pub default_joint_pos_rad: Option<Vec<f32>>,
    pub action_scale: Option<f32>,
    pub kp: Option<f32>,
    pub kd: Option<f32>,
    pub policy_rate_hz: Option<f64>,
    pub obs_scales: Option<ObsScales>,
    pub clip_obs: Option<f32>,
    pub clip_actions: Option<f32>,
    pub est_vel_scale: Option<f32>,
}

/// A model that cannot run on this robot with this configuration.
#[derive(Debug, thiserror::Error)]
pub enum ContractError {
    #[error("model {model}: {message}")]
    Shape { model: String, message: String },
    #[error("model {model}: metadata \"{METADATA_KEY}\" is not valid: {message}")]
    Metadata { model: String, message: String },
    #[error("model {model} contradicts the configuration:\n{problems}")]
    Contradiction { model: String, problems: String },
}

/// The shapes a model presents (batch dimension dropped).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelShapes {
    pub input_name: String,
    pub input_len: usize,
    pub actions_len: Option<usize>,
    pub est_vel_len: Option<usize>,
}

/// The contract in force: what the runtime uses, with every source reconciled.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyContract {
    pub obs_dim: usize,
    pub history_len: usize,
    pub with_docking: bool,
    pub default_pose: Policy<f32>,
    pub action_scale: f32,
    pub kp: f32,
    pub kd: f32,
    pub obs_scales: ObsScales,
    pub clip_obs: f32,
    pub clip_actions: f32,
    pub est_vel_scale: f32,
    /// True if the model carried `himha.metadata`.
    pub from_metadata: bool,
}

impl PolicyContract {
    /// Reconciles the model's shapes and metadata with the configuration.
    pub fn resolve(
        model: &str,
        shapes: &ModelShapes,
        metadata_json: Option<&str>,
        cfg: &Config,
    ) -> Result<PolicyContract, ContractError> {
        let shape_err = |message: String| ContractError::Shape {
            model: model.to_owned(),
            message,
        };
        if shapes.input_name != INPUT_NAME {
            return Err(shape_err(format!(
                "its input is named {:?}, expected {INPUT_NAME:?}",
                shapes.input_name
            )));
        }
        match shapes.actions_len {
            None => return Err(shape_err(format!("it has no output {ACTIONS_NAME:?}"))),
            Some(NUM_ACTIONS) => {}
            Some(n) => {
                return Err(shape_err(format!(
                    "output {ACTIONS_NAME:?} has {n} values, the Aliengo has {NUM_ACTIONS} joints"
                )));
            }
        }
        match shapes.est_vel_len {
            None => {
                return Err(shape_err(format!(
                    "it has no output {EST_VEL_NAME:?} (the velocity estimate the UAV needs); \
                     export it with tools/export_onnx.py"
                )));
            }
            Some(EST_VEL_DIM) => {}
            Some(n) => {
                return Err(shape_err(format!(
                    "output {EST_VEL_NAME:?} has {n} values, expected {EST_VEL_DIM}"
                )));
            }
        }

        let meta: Option<PolicyMetadata> = metadata_json
            .map(|j| {
                serde_json::from_str(j).map_err(|e| ContractError::Metadata {
                    model: model.to_owned(),
                    message: e.to_string(),
                })
            })
            .transpose()?;
        if let Some(m) = &meta
            && m.contract_version != 1
        {
            return Err(ContractError::Metadata {
                model: model.to_owned(),
                message: format!("contract_version {} is not 1", m.contract_version),
            });
        }

        let mut c = Contradictions::new(model);
        let pc = &cfg.policy;
        let history_len = meta
            .as_ref()
            .and_then(|m| m.history_len)
            .unwrap_or(pc.history_len);
        c.int(
            "history_len",
            history_len,
            "policy.history_len",
            pc.history_len,
        );
        if history_len == 0 || !shapes.input_len.is_multiple_of(history_len) {
            return Err(shape_err(format!(
                "input {INPUT_NAME:?} has {} values, not a multiple of the history length {history_len}",
                shapes.input_len
            )));
        }
        let obs_dim = shapes.input_len / history_len;
        if obs_dim != OBS_DIM_HIMHA && obs_dim != OBS_DIM_HIMLOCO {
            return Err(shape_err(format!(
                "input {INPUT_NAME:?} has {} values = {history_len} steps x {obs_dim}; a step must \
                 have 46 (HIM-HA) or 45 (HIMLoco) values",
                shapes.input_len
            )));
        }
        let map = cfg.joints.map();
        let cfg_pose_policy = map.to_policy(&Sdk(cfg.joints.default_pose_rad.sdk_array()));
        if let Some(m) = &meta {
            if let Some(n) = m.obs_dim
                && n != obs_dim
            {
                return Err(shape_err(format!(
                    "metadata obs_dim = {n} but the input shape gives {obs_dim} per step"
                )));
            }
            if let Some(v) = &m.variant {
                let expected = if obs_dim == OBS_DIM_HIMHA {
                    "himha"
                } else {
                    "himloco"
                };
                if v != expected {
                    return Err(shape_err(format!(
                        "metadata variant = {v:?} but {obs_dim} values per step means {expected:?}"
                    )));
                }
            }
            if let Some(order) = &m.history_order
                && order != "newest_first"
            {
                c.push(format!(
                    "history_order: model says {order:?}, himha feeds \"newest_first\" (HIMLoco's order)"
                ));
            }
            if let Some(names) = &m.joint_names {
                let cfg_names = map.policy_joint_names();
                if names.len() != 12 || names.iter().zip(cfg_names).any(|(a, b)| a != b) {
                    c.push(format!(
                        "joint order: model joint_names = {names:?}, joints.sdk_index_of_policy = {:?} \
                         gives {cfg_names:?}",
                        map.sdk_index_of_policy()
                    ));
                }
            }
            if let Some(pose) = &m.default_joint_pos_rad
                && (pose.len() != 12
                    || pose
                        .iter()
                        .zip(cfg_pose_policy.0)
                        .any(|(a, b)| !close(*a, b)))
            {
                c.push(format!(
                    "default pose: model default_joint_pos_rad = {pose:?}, joints.default_pose_rad \
                         gives {:?} (policy order)",
                    cfg_pose_policy.0
                ));
            }
            c.float(
                "action_scale",
                m.action_scale,
                "policy.action_scale",
                pc.action_scale,
            );
            c.float("kp", m.kp, "policy.kp", pc.kp);
            c.float("kd", m.kd, "policy.kd", pc.kd);
            c.float("clip_obs", m.clip_obs, "policy.clip_obs", pc.clip_obs);
            c.float(
                "clip_actions",
                m.clip_actions,
                "policy.clip_actions",
                pc.clip_actions,
            );
            c.float(
                "est_vel_scale",
                m.est_vel_scale,
                "policy.est_vel_scale",
                pc.est_vel_scale,
            );
            if let Some(s) = &m.obs_scales {
                let cs = &pc.obs_scales;
                let same = s.command.iter().zip(cs.command).all(|(a, b)| close(*a, b))
                    && close(s.ang_vel, cs.ang_vel)
                    && close(s.dof_pos, cs.dof_pos)
                    && close(s.dof_vel, cs.dof_vel);
                if !same {
                    c.push(format!("obs_scales: model {s:?}, policy.obs_scales {cs:?}"));
                }
            }
            if let Some(rate) = m.policy_rate_hz {
                let cfg_rate = cfg.control_loop.rate_hz / cfg.control_loop.policy_decimation as f64;
                if (rate - cfg_rate).abs() > 1e-6 * rate.max(1.0) {
                    c.push(format!(
                        "policy_rate_hz: model {rate}, loop.rate_hz / loop.policy_decimation = {cfg_rate}"
                    ));
                }
            }
        }
        c.finish()?;
        Ok(PolicyContract {
            obs_dim,
            history_len,
            with_docking: obs_dim == OBS_DIM_HIMHA,
            default_pose: cfg_pose_policy,
            action_scale: pc.action_scale,
            kp: pc.kp,
            kd: pc.kd,
            obs_scales: pc.obs_scales.clone(),
            clip_obs: pc.clip_obs,
            clip_actions: pc.clip_actions,
            est_vel_scale: pc.est_vel_scale,
            from_metadata: meta.is_some(),
        })
    }
}

fn close(a: f32, b: f32) -> bool {
    (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1.0)
}

struct Contradictions {
    model: String,
    lines: Vec<String>,
}

impl Contradictions {
    fn new(model: &str) -> Contradictions {
        Contradictions {
            model: model.to_owned(),
            lines: Vec::new(),
        }
    }

    fn push(&mut self, line: String) {
        self.lines.push(line);
    }

    fn float(&mut self, what: &str, model: Option<f32>, key: &str, cfg: f32) {
        if let Some(m) = model
            && !close(m, cfg)
        {
            self.push(format!("{what}: model {m}, {key} = {cfg}"));
        }
    }

    fn int(&mut self, what: &str, model: usize, key: &str, cfg: usize) {
        if model != cfg {
            self.push(format!("{what}: model {model}, {key} = {cfg}"));
        }
    }

    fn finish(self) -> Result<(), ContractError> {
        if self.lines.is_empty() {
            return Ok(());
        }
        Err(ContractError::Contradiction {
            model: self.model,
            problems: self
                .lines
                .iter()
                .map(|l| format!("  - {l}"))
                .collect::<Vec<_>>()
                .join("\n"),
        })
    }
}
