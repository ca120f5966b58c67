//! Control: the PD law, the safety supervisor, the mode state machine, the real-time loop and
//! the service around it.

pub mod controller;
pub mod pd;
pub mod policy_step;
pub mod rt;
pub mod service;
pub mod signals;
pub mod stance;
pub mod stats;
pub mod supervisor;
pub mod timing;

pub use controller::{Controller, Envelope, Mode, Reply, Request, Source, TickInput};
pub use supervisor::{SafeCmd, Supervisor, TripCause};
