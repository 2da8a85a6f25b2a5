//! `autointervene piper ...`: PiPER CAN tools (issue 5). Wiring only; the protocol lives in `robot`.

use clap::Subcommand;

/// PiPER CAN commands.
#[derive(Debug, Subcommand)]
pub enum PiperCmd {}

pub fn run(cmd: PiperCmd) -> anyhow::Result<()> {
    match cmd {}
}
