//! `himha link` and `himha uav`.

use clap::Args;

/// `himha link`: the link as a process of its own.
#[derive(Debug, Args)]
pub struct LinkArgs {}

/// `himha uav`: a UAV-side bench tool.
#[derive(Debug, Args)]
pub struct UavArgs {}

pub fn link(_args: LinkArgs) -> anyhow::Result<i32> {
    anyhow::bail!("himha link is not built yet")
}

pub fn uav(_args: UavArgs) -> anyhow::Result<i32> {
    anyhow::bail!("himha uav is not built yet")
}
