//! `autointervene piper ...`: PiPER CAN tools (issue 5). Wiring only; the protocol, the log
//! formats and the driver live in `robot`.

use anyhow::{bail, Context};
use clap::{Subcommand, ValueEnum};
use robot::clock::{Clock, MonotonicClock};
use robot::driver::{ArmDriver, DriverConfig};
use robot::jsonl;
use robot::protocol::{FirmwareVersion, MitFormat};
use robot::transport::candump::CandumpWriter;
use robot::transport::CanTransport;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// PiPER CAN commands.
#[derive(Debug, Subcommand)]
pub enum PiperCmd {
    /// Decode a `candump -L` log: one JSON line per frame on stdout, an `error` line for a frame
    /// (or log line) that does not decode.
    Decode {
        /// The log file, or `-` for standard input.
        #[arg(value_name = "LOG")]
        file: PathBuf,
        /// MIT frame layout: `legacy` (firmware before S-V1.8-8, piper_sdk 0.6.2) or `v188`.
        #[arg(long, value_enum, default_value_t = Mit::Legacy)]
        mit_format: Mit,
        /// Only frames seen on this interface.
        #[arg(long)]
        iface: Option<String>,
    },
    /// Encode typed messages (JSON lines, the objects `piper decode` prints) as `candump -L`
    /// lines. Nothing is written unless every line encodes.
    Encode {
        /// JSON-lines input; standard input when absent.
        input: Option<PathBuf>,
        /// Write the log here (via a temporary file and a rename) instead of standard output.
        #[arg(short, long)]
        output: Option<PathBuf>,
        /// Interface name for lines without `iface`.
        #[arg(long, default_value = "can0")]
        iface: String,
        /// MIT frame layout.
        #[arg(long, value_enum, default_value_t = Mit::Legacy)]
        mit_format: Mit,
        /// Spacing of lines without `t`, in microseconds (starting at 0).
        #[arg(long, default_value_t = 1000)]
        step_us: u64,
    },
    /// Connect to one arm read-only (firmware and limit queries, as piper_sdk does on connect;
    /// nothing is enabled or moved) and print its status as JSON.
    Status {
        /// SocketCAN interface, e.g. `can0` (up at 1 Mbit/s).
        #[arg(long, required_unless_present = "sim", conflicts_with = "sim")]
        can: Option<String>,
        /// Talk to a simulated arm on an in-process bus instead.
        #[arg(long)]
        sim: bool,
        /// Firmware of the simulated arm.
        #[arg(long, default_value = "S-V1.8-6", requires = "sim")]
        sim_firmware: String,
        /// How long to listen, seconds.
        #[arg(long, default_value_t = 1.0)]
        duration: f64,
    },
}

/// MIT frame layout on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Mit {
    /// Firmware before S-V1.8-8.
    Legacy,
    /// Firmware S-V1.8-8 and later.
    V188,
}

impl From<Mit> for MitFormat {
    fn from(m: Mit) -> Self {
        match m {
            Mit::Legacy => MitFormat::Legacy,
            Mit::V188 => MitFormat::V188,
        }
    }
}

/// Run a `piper` subcommand.
pub fn run(cmd: PiperCmd) -> anyhow::Result<()> {
    match cmd {
        PiperCmd::Decode {
            file,
            mit_format,
            iface,
        } => decode(file, mit_format.into(), iface),
        PiperCmd::Encode {
            input,
            output,
            iface,
            mit_format,
            step_us,
        } => encode(input, output, &iface, mit_format.into(), step_us),
        PiperCmd::Status {
            can,
            sim,
            sim_firmware,
            duration,
        } => status(can, sim, &sim_firmware, duration),
    }
}

/// The file at `path` (`None` or `-`: standard input) and the name its errors give it.
fn input(path: Option<&PathBuf>) -> anyhow::Result<(Box<dyn BufRead>, String)> {
    match path.filter(|p| p.as_os_str() != "-") {
        Some(p) => {
            let f = fileio::open_input(p).with_context(|| format!("opening {}", p.display()))?;
            Ok((Box::new(BufReader::new(f)), p.display().to_string()))
        }
        None => Ok((Box::new(std::io::stdin().lock()), "standard input".into())),
    }
}

fn decode(log: PathBuf, mit: MitFormat, iface: Option<String>) -> anyhow::Result<()> {
    let (reader, name) = input(Some(&log))?;
    let mut out = BufWriter::new(std::io::stdout().lock());
    let (ok, bad) = jsonl::decode_log(reader, &name, mit, iface.as_deref(), &mut out)?;
    out.flush()?;
    tracing::info!("{ok} frames decoded, {bad} errors");
    Ok(())
}

fn encode(
    input_path: Option<PathBuf>,
    output: Option<PathBuf>,
    iface: &str,
    mit: MitFormat,
    step_us: u64,
) -> anyhow::Result<()> {
    robot::transport::candump::check_iface(iface).map_err(|e| anyhow::anyhow!("--iface: {e}"))?;
    let (reader, name) = input(input_path.as_ref())?;
    let recs = jsonl::encode_log(reader, &name, iface, step_us, mit)?;
    match output {
        Some(path) => {
            let mut w = CandumpWriter::create(&path)?;
            for r in &recs {
                w.write(r)?;
            }
            w.finish()?;
        }
        None => {
            let mut out = BufWriter::new(std::io::stdout().lock());
            for r in &recs {
                writeln!(out, "{}", r.to_line())?;
            }
            out.flush()?;
        }
    }
    Ok(())
}

fn status(can: Option<String>, sim: bool, sim_firmware: &str, duration: f64) -> anyhow::Result<()> {
    if !(duration.is_finite() && duration > 0.0 && duration <= 3600.0) {
        bail!("--duration must be in (0, 3600] seconds, got {duration}");
    }
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let mut _sim_thread = None;
    let transport: Box<dyn CanTransport> = if sim {
        let fw = FirmwareVersion::parse(sim_firmware)?;
        let (port, thread) = robot::sim_arm::SimArm::on_own_bus(fw, clock.clone());
        _sim_thread = Some(thread);
        Box::new(port)
    } else {
        open_socketcan(can.as_deref().unwrap_or("can0"), clock.clone())?
    };
    let mut driver = ArmDriver::new(transport, DriverConfig::single("arm"));
    let (report, faults) = driver.listen(clock.as_ref(), Duration::from_secs_f64(duration));
    let v = serde_json::json!({ "status": report, "faults": faults, "listened_s": duration });
    println!("{}", serde_json::to_string_pretty(&v)?);
    Ok(())
}

#[cfg(target_os = "linux")]
fn open_socketcan(iface: &str, clock: Arc<dyn Clock>) -> anyhow::Result<Box<dyn CanTransport>> {
    Ok(Box::new(
        robot::transport::socketcan::SocketCanTransport::open(iface, clock)?,
    ))
}

#[cfg(not(target_os = "linux"))]
fn open_socketcan(iface: &str, _clock: Arc<dyn Clock>) -> anyhow::Result<Box<dyn CanTransport>> {
    bail!("SocketCAN ({iface}) is Linux only; use --sim")
}
