//! The UAV side of docking in simulation: the reference client that flies the simulated
//! quadrotor onto the walking robot's plate, using only what a real UAV would have — himha's
//! zenoh topics (Imu, TwistStamped, docking status; docking requests out) and its own sensors
//! and rotors (the plant's, on an iceoryx2 instance of their own). See `docs/uav-sim.md`.
//!
//! - [`law`]: the position laws (PI acquisition; PID, SMC, NFTSMC, NFTSMC-BF tracking);
//! - [`attitude`]: force to attitude and thrust, the attitude law, the Iris mixer;
//! - [`safety`]: the Safety Period's two windowed conditions;
//! - [`phase`]: acquisition / tracking / landing, aborts and retries;
//! - [`target`]: the plate's position between marker fixes (himha's velocity, or none);
//! - [`pilot`]: all of it together, fed by the client, no IO of its own;
//! - [`fly`]: the client's channels and its loop (`himha uav fly`).

pub mod attitude;
pub mod fly;
pub mod law;
pub mod phase;
pub mod pilot;
pub mod safety;
pub mod target;
