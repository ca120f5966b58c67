//! `himha plant`: a plant alone, the robot's side of the protocol on robot.address.

use std::net::SocketAddr;
use std::path::Path;
use std::time::Duration;

use anyhow::Result;

use himha::control::signals;
use himha::plant::PlantOptions;

use crate::cli::sim::PlantArgs;
use crate::cli::{Overrides, load_config};

pub fn plant(
    config: &Path,
    bind: Option<SocketAddr>,
    args: &PlantArgs,
    instance: Option<String>,
) -> Result<i32> {
    let mut cfg = load_config(config, &Overrides::none())?;
    args.apply(&mut cfg)?;
    signals::install();
    let addr = bind.unwrap_or(cfg.robot.address);
    let plant = himha::plant::spawn_configured(
        &cfg,
        addr,
        PlantOptions {
            truth_instance: Some(instance.unwrap_or_else(|| cfg.ipc.instance.clone())),
        },
    )?;
    tracing::info!("{} listening on {}", plant.describe(), plant.addr());
    while !signals::received() {
        std::thread::sleep(Duration::from_millis(50));
    }
    let s = plant.status();
    println!(
        "plant: {} commands, {} replies, {} rejected commands",
        s.commands, s.replies, s.rejected_commands
    );
    if s.truth.is_some() {
        let scene = cfg.plant.mujoco.scene.parse().ok();
        println!("{}", plant.truth_stats().summary(scene.as_ref()));
    }
    Ok(0)
}
