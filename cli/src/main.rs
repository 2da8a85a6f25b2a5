//! `autointervene`: the command line of AutoIntervene (SPEC.md section 9).
//!
//! This binary parses arguments and wires the library crates together; every algorithm lives
//! in `engine`, `policy_adapters` or `robot`. Each command group has its own module.

mod baseline;
mod deploy;
mod engine_cmds;
mod piper;
mod policy;
mod sim;
mod sim_demo;
mod sim_handoff;
mod stage2;
mod train;

use clap::{Parser, Subcommand};

/// Deploy action-chunking robot policies safely: retrieval-based support monitoring with
/// calibrated, bidirectional policy/operator handoff.
#[derive(Debug, Parser)]
#[command(name = "autointervene", version, about, long_about = None)]
struct Cli {
    /// Log verbosity (error, warn, info, debug, trace), or a tracing filter such as
    /// `engine=debug`. Logs go to stderr; RUST_LOG overrides this.
    #[arg(long, global = true, default_value = "info")]
    log: String,

    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Build, extend and inspect visual-action memory files.
    #[command(subcommand)]
    Memory(engine_cmds::MemoryCmd),
    /// Compute per-mode thresholds from held-out calibration trajectories (SPEC section 7).
    Calibrate(engine_cmds::CalibrateArgs),
    /// Replay recorded trajectories through the monitor, one JSON line per evaluation.
    Replay(engine_cmds::ReplayArgs),
    /// Benchmark retrieval and scoring on synthetic memories; prints a table.
    Bench(engine_cmds::BenchArgs),
    /// Deploy a policy on a rig under the monitor: the intervention loop, recorded to MCAP.
    Deploy(Box<deploy::DeployArgs>),
    /// Run and benchmark deployed policies (ACT, Diffusion Policy, Flow Matching heads).
    #[command(subcommand)]
    Policy(policy::PolicyCmd),
    /// Decode, encode and inspect AgileX PiPER CAN traffic.
    #[command(subcommand)]
    Piper(piper::PiperCmd),
    /// Intervention segments of recorded rollouts (Stage II).
    #[command(subcommand)]
    Segments(stage2::SegmentsCmd),
    /// Plan the next adaptation round (Stage II).
    #[command(subcommand)]
    Adapt(stage2::AdaptCmd),
    /// Train a policy package (ACT, Diffusion Policy or Flow Matching) on a round's manifest.
    Train(Box<train::TrainArgs>),
    /// The simulated bimanual PiPER rig (MuJoCo): renders, expert demonstrations, rollouts.
    #[command(subcommand)]
    Sim(sim::SimCmd),
    /// Export recordings for training (a LeRobot dataset).
    #[command(subcommand)]
    Export(stage2::ExportCmd),
    /// Baseline handoff monitors (LazyDAgger, RND-DAgger): fit their learned parts.
    #[command(subcommand)]
    Baseline(baseline::BaselineCmd),
}

fn main() -> std::process::ExitCode {
    // Mesa's implicit Vulkan layer VK_LAYER_MESA_device_select looks for a Wayland or X display
    // when a Vulkan instance is created and prints an error on a headless machine. It only
    // reorders adapters, and the GPU backend chooses its adapter itself, so it is switched off
    // (before any thread exists) unless the user set it.
    if std::env::var_os("NODEVICE_SELECT").is_none() {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
    let cli = Cli::parse();
    init_logging(&cli.log);
    let result = execute(cli.command);
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn execute(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Memory(cmd) => engine_cmds::memory(cmd),
        Command::Calibrate(args) => engine_cmds::calibrate(args),
        Command::Replay(args) => engine_cmds::replay(args),
        Command::Bench(args) => engine_cmds::bench(args),
        Command::Deploy(args) => deploy::run(*args),
        Command::Policy(cmd) => policy::run(cmd),
        Command::Piper(cmd) => piper::run(cmd),
        Command::Segments(cmd) => stage2::segments(cmd),
        Command::Adapt(cmd) => stage2::adapt(cmd),
        Command::Train(args) => train::run(*args),
        Command::Sim(cmd) => sim::run(cmd),
        Command::Export(cmd) => stage2::export(cmd),
        Command::Baseline(cmd) => baseline::run(cmd),
    }
}

fn init_logging(level: &str) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env()
        .or_else(|_| EnvFilter::try_new(level))
        .unwrap_or_else(|_| EnvFilter::new("info"));
    // Colour only on a terminal: a log written to a file or a pipe stays plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(ansi)
        .init();
}

#[cfg(test)]
mod tests {
    /// clap's own checks of every command and option (a debug build runs them when a command
    /// is parsed; two options of one name made `deploy` panic there).
    #[test]
    fn every_command_line_is_well_formed() {
        use clap::CommandFactory;
        super::Cli::command().debug_assert();
    }
}
