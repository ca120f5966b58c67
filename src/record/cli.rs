//! `himha record` and `himha plot`.

use clap::Args;

/// `himha record`.
#[derive(Debug, Args)]
pub struct RecordArgs {}

/// `himha plot`.
#[derive(Debug, Args)]
pub struct PlotArgs {}

pub fn record(_args: RecordArgs) -> anyhow::Result<i32> {
    anyhow::bail!("himha record is not built yet")
}

pub fn plot(_args: PlotArgs) -> anyhow::Result<i32> {
    anyhow::bail!("himha plot is not built yet")
}
