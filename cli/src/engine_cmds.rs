//! Engine commands: `memory`, `calibrate`, `replay`, `bench` (SPEC.md section 9).

use clap::{Args, Subcommand};

#[derive(Debug, Subcommand)]
pub enum MemoryCmd {}

#[derive(Debug, Args)]
pub struct CalibrateArgs {}

#[derive(Debug, Args)]
pub struct ReplayArgs {}

#[derive(Debug, Args)]
pub struct BenchArgs {}

pub fn memory(cmd: MemoryCmd) -> anyhow::Result<()> {
    match cmd {}
}

pub fn calibrate(_args: CalibrateArgs) -> anyhow::Result<()> {
    anyhow::bail!("calibrate is being built")
}

pub fn replay(_args: ReplayArgs) -> anyhow::Result<()> {
    anyhow::bail!("replay is being built")
}

pub fn bench(_args: BenchArgs) -> anyhow::Result<()> {
    anyhow::bail!("bench is being built")
}
