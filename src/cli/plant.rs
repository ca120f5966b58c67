//! `himha plant`: a plant alone, the robot's side of the protocol on robot.address.

use std::net::SocketAddr;
use std::path::Path;
use std::time::Duration;

use anyhow::{Context, Result};

use himha::control::signals;
use himha::plant::{PlantOptions, Scene};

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
    // On stdout, so a caller that asked for port 0 learns the port.
    println!(
        "himha plant: {} listening on {}",
        plant.describe(),
        plant.addr()
    );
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

/// `himha scene NAME`: the composed MJCF, so tools (the renderer, a trainer) load the very scene.
/// With `uav` (`X,Y[,YAW_DEG]`), the quadrotor stands there (`himha::plant::uav`).
pub fn scene_xml(
    name: &str,
    config: Option<&Path>,
    out: Option<&Path>,
    uav: Option<&str>,
) -> Result<i32> {
    let scene: Scene = name.parse()?;
    let model = match config {
        Some(c) => {
            let cfg = load_config(c, &Overrides::none())?;
            cfg.resolve(&cfg.plant.mujoco.model)
        }
        None => crate::cli::find_config(Path::new("assets/aliengo/aliengo.xml")),
    };
    let text = std::fs::read_to_string(&model).with_context(|| format!("{}", model.display()))?;
    let mut xml = scene
        .compose(&text)
        .map_err(|e| anyhow::anyhow!("{}: {e}", model.display()))?;
    if let Some(spec) = uav {
        let start = himha::plant::uav::UavStart::parse(spec, &scene).map_err(anyhow::Error::msg)?;
        xml = himha::plant::uav::add_to_xml(&xml, &start)
            .map_err(|e| anyhow::anyhow!("{}: {e}", model.display()))?;
    }
    match out {
        Some(p) => std::fs::write(p, xml).with_context(|| format!("{}", p.display()))?,
        None => print!("{xml}"),
    }
    Ok(0)
}
