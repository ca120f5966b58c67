//! The policy runtime: the contract read from the model, the observation history, and the
//! ONNX session.

pub mod contract;
pub mod observation;
pub mod onnx;

pub use onnx::{OnnxPolicy, PolicyLoadError, SessionSettings};

/// Runs a network on an observation history. The real one is [`OnnxPolicy`].
pub trait PolicyEngine {
    /// Fills `actions` (policy order, raw) and `est_vel` (network units) from `obs_history`.
    fn infer(
        &mut self,
        obs_history: &[f32],
        actions: &mut [f32; 12],
        est_vel: &mut [f32; 3],
    ) -> Result<(), InferError>;
}

/// Why a policy step produced nothing usable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum InferError {
    #[error("the inference runtime failed")]
    Runtime,
    #[error("the network output a NaN or infinite value")]
    NonFinite,
}
