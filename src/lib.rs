//! himha: the quadruped side of UAV–quadruped docking on a Unitree Aliengo.
//!
//! The crate is a library (everything testable) plus the `himha` binary. See
//! `docs/architecture.md` for the flow of one tick and the module boundaries.

pub mod cdr;
pub mod clock;
pub mod config;
pub mod control;
pub mod ipc;
pub mod link;
pub mod plant;
pub mod policy;
pub mod record;
pub mod replay;
pub mod robot;
pub mod scene;
pub mod uav;
