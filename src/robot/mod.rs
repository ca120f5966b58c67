//! Everything that touches the Aliengo's low-level protocol.

pub mod joints;
pub mod kinematics;
pub mod udp;
pub mod wire;
