//! Local IPC: the service's state out and requests in, over iceoryx2 shared memory, plus the
//! allocation-free queues that keep iceoryx2 itself off the real-time thread.

pub mod ring;
pub mod service;
pub mod types;
pub mod wake;

pub use types::{CommandMsg, LocoState, ReplyMsg, StateArrival};
