//! `himha plant`: the plant alone, the robot's side of the protocol on robot.address.

use std::net::SocketAddr;
use std::path::Path;
use std::time::Duration;

use anyhow::{Context, Result};

use himha::control::signals;
use himha::plant::PlantHandle;

use crate::cli::{Overrides, load_config};

pub fn plant(config: &Path, bind: Option<SocketAddr>) -> Result<i32> {
    let cfg = load_config(config, &Overrides::none())?;
    signals::install();
    let addr = bind.unwrap_or(cfg.robot.address);
    let plant = PlantHandle::spawn(&cfg.plant, addr)
        .with_context(|| format!("stub plant: cannot bind {addr}"))?;
    tracing::info!("stub plant listening on {}", plant.addr());
    while !signals::received() {
        std::thread::sleep(Duration::from_millis(50));
    }
    let s = plant.status();
    println!(
        "plant: {} commands, {} replies, {} rejected commands",
        s.commands, s.replies, s.rejected_commands
    );
    Ok(0)
}
