//! The stub leg plant: the robot's side of the protocol, for bench tests without a robot.

pub mod model;
pub mod server;

pub use model::StandPlant;
pub use server::{PlantHandle, PlantStatus};
