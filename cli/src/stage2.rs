//! Stage II commands: `segments`, `export`, `adapt` (issue 9; the formats are
//! `docs/recording.md`).
//!
//! Parsing and wiring only: every computation is a `runtime` call.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::{Context as _, Result};
use clap::Subcommand;
use runtime::adapt::{Examples, Manifest};
use runtime::recording::expand_paths;

/// `autointervene export ...`
#[derive(Debug, Subcommand)]
pub enum ExportCmd {
    /// Write recordings (demonstrations, intervention segments, rollouts) as a LeRobot dataset
    /// (format v3.0, LeRobot 0.4's `LeRobotDataset`): one episode per recording, camera frames
    /// as `image` features (the recorded JPEGs), `observation.state`, `action`, and an
    /// `intervention` column (1 for segments and operator-executed rollout steps, 0 otherwise).
    Lerobot {
        /// The dataset directory to create (must not exist; written whole or not at all).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Export the trajectories of an adaptation manifest (`adapt plan`) with its per-frame
        /// `sample_weight` column, instead of RECORDING arguments.
        #[arg(long, value_name = "MANIFEST.json", conflicts_with = "recordings")]
        manifest: Option<PathBuf>,
        /// `robot_type` in meta/info.json.
        #[arg(long, default_value = "piper_bimanual")]
        robot_type: String,
        /// Recordings (.mcap files or directories), one episode each, in order.
        #[arg(value_name = "RECORDING", required_unless_present = "manifest")]
        recordings: Vec<PathBuf>,
    },
}

pub fn export(cmd: ExportCmd) -> Result<()> {
    use runtime::export::lerobot::{ExportInput, ExportOptions};
    match cmd {
        ExportCmd::Lerobot {
            out,
            manifest,
            robot_type,
            recordings,
        } => {
            let inputs = match &manifest {
                Some(m) => ExportInput::of_manifest(&Manifest::load(m)?),
                None => ExportInput::of_recordings(&expand_paths(&recordings)?),
            };
            let options = ExportOptions {
                robot_type,
                ..ExportOptions::default()
            };
            runtime::export::lerobot::export(&inputs, &out, &options)?;
            Ok(())
        }
    }
}

/// `autointervene adapt ...`
#[derive(Debug, Subcommand)]
pub enum AdaptCmd {
    /// Write the next round's training manifest: D(k+1) = D(k) + the new intervention segments,
    /// with per-example sampling weights lambda_mix / N_old for D(k) and
    /// (1 - lambda_mix) / N_new for the segments (the paper's adaptation section; the
    /// derivation is in `runtime::adapt` and docs/recording.md).
    Plan {
        /// The manifest to write (JSON, whole or not at all).
        #[arg(long, value_name = "MANIFEST.json")]
        out: PathBuf,
        /// The previous round's manifest: its trajectories are D(k).
        #[arg(long, value_name = "MANIFEST.json")]
        previous: Option<PathBuf>,
        /// Recordings (demonstrations, earlier segments) that form D(k) (with --previous: added
        /// to it). Files or directories.
        #[arg(long, num_args = 1.., value_name = "RECORDING")]
        base: Vec<PathBuf>,
        /// The new intervention segments ΔD(k) (files or directories).
        #[arg(long, num_args = 1.., value_name = "SEGMENT")]
        segments: Vec<PathBuf>,
        /// Sampling weight of D(k), a number or a fraction such as 2/3.
        #[arg(long, default_value = "2/3", value_parser = runtime::adapt::parse_fraction)]
        lambda_mix: f64,
        /// Count only full H-step chunks as examples (default: every step, chunks padded).
        #[arg(long, value_name = "H")]
        full_windows: Option<u64>,
    },
}

pub fn adapt(cmd: AdaptCmd) -> Result<()> {
    match cmd {
        AdaptCmd::Plan {
            out,
            previous,
            base,
            segments,
            lambda_mix,
            full_windows,
        } => {
            evaluation::stages::plan_round(&evaluation::stages::RoundPlan {
                out,
                previous,
                base,
                segments,
                lambda_mix,
                examples: match full_windows {
                    Some(h) => Examples::FullWindows { horizon: h },
                    None => Examples::EveryStep,
                },
            })?;
            Ok(())
        }
    }
}

/// `autointervene segments ...`
#[derive(Debug, Subcommand)]
pub enum SegmentsCmd {
    /// Cut the operator-controlled intervals of successful rollouts into segment recordings.
    ///
    /// A segment starts at the cut-in step (the first step the operator executed) and ends at
    /// the cut-out (the first step the policy executed again) or at the episode's end; it keeps
    /// the interval's steps, images (as stored), proposals and evaluations, and a `/segment`
    /// message naming its origin (`docs/recording.md`). Demonstrations and unsuccessful
    /// episodes give none. Prints one JSON line per segment written.
    Extract {
        /// Directory for the segment recordings (created if missing; files are never replaced).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Leave out intervals shorter than this many steps.
        #[arg(long, default_value_t = 1, value_name = "N")]
        min_steps: u64,
        /// Recordings (.mcap files, or directories of them).
        #[arg(required = true, value_name = "RECORDING")]
        recordings: Vec<PathBuf>,
    },
}

pub fn segments(cmd: SegmentsCmd) -> Result<()> {
    match cmd {
        SegmentsCmd::Extract {
            out,
            min_steps,
            recordings,
        } => {
            let mut stdout = std::io::stdout().lock();
            evaluation::stages::extract_segments(
                &evaluation::stages::SegmentCut {
                    out,
                    recordings,
                    min_steps,
                },
                &mut |s| {
                    serde_json::to_writer(&mut stdout, s)?;
                    writeln!(stdout).context("cannot write to stdout")?;
                    Ok(())
                },
            )?;
            Ok(())
        }
    }
}
