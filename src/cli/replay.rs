//! `himha replay`: the loop's policy pipeline offline over recorded state frames.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use himha::policy::OnnxPolicy;

use crate::cli::{Overrides, load_config};

/// Where the frames come from (one of them, clap makes sure).
pub struct Sources {
    pub frames: Option<PathBuf>,
    pub pcap: Option<PathBuf>,
    pub mcap: Option<PathBuf>,
}

pub fn replay(config: &Path, src: Sources, out: &Path, command: &str, docking: u8) -> Result<i32> {
    let cfg = load_config(config, &Overrides::none())?;
    let command = parse_command(command)?;
    let frames = match (src.frames, src.pcap, src.mcap) {
        (Some(f), _, _) => himha::replay::frames_from_raw(&f)?,
        (None, Some(p), _) => himha::replay::frames_from_pcap(&p)?,
        (None, None, Some(m)) => himha::record::frames_from_mcap(&m)?,
        (None, None, None) => bail!("give --frames, --pcap or --mcap"),
    };
    let (engine, contract) = OnnxPolicy::load(&cfg.resolve(&cfg.policy.model), &cfg)?;
    let file = std::fs::File::create(out).with_context(|| format!("{}", out.display()))?;
    let mut w = std::io::BufWriter::new(file);
    let n = himha::replay::replay(
        &cfg,
        engine,
        contract,
        &frames,
        command,
        docking != 0,
        &mut w,
    )?;
    std::io::Write::flush(&mut w)?;
    println!(
        "replayed {} frames: {n} policy steps -> {}",
        frames.len(),
        out.display()
    );
    Ok(0)
}

pub fn parse_command(s: &str) -> Result<[f32; 3]> {
    let v: Vec<f32> = s
        .split(',')
        .map(|x| x.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--command {s:?}: expected VX,VY,WZ"))?;
    match v[..] {
        [a, b, c] if v.iter().all(|x| x.is_finite()) => Ok([a, b, c]),
        _ => bail!("--command {s:?}: expected three numbers VX,VY,WZ"),
    }
}
