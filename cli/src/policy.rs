//! `autointervene policy ...`: run and benchmark policy packages (issue 4). Wiring only; the
//! heads and runtimes live in `policy_adapters`.

use clap::Subcommand;

/// Policy commands.
#[derive(Debug, Subcommand)]
pub enum PolicyCmd {}

pub fn run(cmd: PolicyCmd) -> anyhow::Result<()> {
    match cmd {}
}
