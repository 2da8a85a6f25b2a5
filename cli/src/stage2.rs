//! Stage II commands: `segments`, `export`, `adapt` (issue 9; the formats are
//! `docs/recording.md`).
//!
//! Parsing and wiring only: every computation is a `runtime` call.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::{Context as _, Result};
use clap::Subcommand;
use runtime::recording::{expand_paths, Recording};
use runtime::segments::{ExtractOptions, Extraction};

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
            let paths = expand_paths(&recordings)?;
            let mut stdout = std::io::stdout().lock();
            let (mut written, mut steps) = (0usize, 0u64);
            for path in &paths {
                let rec = Recording::open(path)?;
                match runtime::segments::extract(&rec, &out, &ExtractOptions { min_steps })? {
                    Extraction::Skipped(why) => {
                        tracing::info!("{}: no segments: {why}", path.display());
                    }
                    Extraction::Segments(segs) => {
                        for s in segs {
                            written += 1;
                            steps += s.info.end_step - s.info.first_step;
                            serde_json::to_writer(&mut stdout, &s)?;
                            writeln!(stdout).context("cannot write to stdout")?;
                        }
                    }
                }
            }
            tracing::info!(
                "wrote {written} segments ({steps} steps) from {} recordings into {}",
                paths.len(),
                out.display()
            );
            Ok(())
        }
    }
}
