//! The zenoh link to the UAV: docking requests in, IMU and estimated velocity out. It talks to
//! the loop only through the iceoryx2 IPC, on its own threads.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::thread::JoinHandle;

use crate::config::LinkConfig;

pub mod cli;

/// A link that could not start.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("link: {0}")]
    Other(String),
}

/// What a finished link saw.
#[derive(Debug, Clone, Default)]
pub struct LinkReport {}

impl std::fmt::Display for LinkReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "UAV link: ")
    }
}

/// Starts the link on its own thread; it ends when `stop` is set.
pub fn spawn(
    _cfg: &LinkConfig,
    _instance: &str,
    _stop: Arc<AtomicBool>,
) -> Result<JoinHandle<LinkReport>, LinkError> {
    Err(LinkError::Other("the zenoh link is not built yet".into()))
}
