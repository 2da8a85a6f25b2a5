//! What a long step shows while it runs: on a terminal a progress bar, elsewhere (a log file,
//! a pipe) no bar but a log line at most every 30 s. The command line's `train`, `sim eval`
//! and `sim demos` and `sim demo`'s stages show their steps through here.

use std::io::IsTerminal as _;
use std::sync::{Mutex, OnceLock};
use std::time::Instant;

use anyhow::{Context as _, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use training::{Event, Report, TrainOptions};

use crate::open::{open_worker, WorkerSpec};
use crate::rollouts::{evaluate, Evaluation};
use crate::EvalSummary;

/// Whether the log goes to a terminal (stderr).
pub fn on_terminal() -> bool {
    std::io::stderr().is_terminal()
}

/// The process's bars, drawn together on the terminal (a whole run's bar above the bar of
/// the step it is in).
fn multi() -> &'static MultiProgress {
    static MULTI: OnceLock<MultiProgress> = OnceLock::new();
    MULTI.get_or_init(MultiProgress::new)
}

/// A bar of `len` units in `template` (indicatif's), drawn only on a terminal, below the bars
/// already shown.
pub fn bar(len: u64, template: &str) -> ProgressBar {
    let bar = if on_terminal() {
        multi().add(ProgressBar::new(len))
    } else {
        let bar = ProgressBar::new(len);
        bar.set_draw_target(ProgressDrawTarget::hidden());
        bar
    };
    bar.set_style(
        ProgressStyle::with_template(template)
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar
}

/// Calls `log` with a line at most every 30 s, off a terminal only (where the bar is hidden).
pub struct Periodic {
    quiet: bool,
    last: Mutex<Instant>,
}

impl Periodic {
    /// Starts the 30 s from now.
    pub fn new() -> Periodic {
        Periodic {
            quiet: !on_terminal(),
            last: Mutex::new(Instant::now()),
        }
    }

    /// Logs `text()` at INFO when 30 s have passed since the last line.
    pub fn line(&self, text: impl FnOnce() -> String) {
        let mut last = self.last.lock().unwrap_or_else(|e| e.into_inner());
        if self.quiet && last.elapsed().as_secs() >= 30 {
            *last = Instant::now();
            tracing::info!("{}", text());
        }
    }
}

impl Default for Periodic {
    fn default() -> Periodic {
        Periodic::new()
    }
}

/// Trains `o` ([`training::train`]) with a bar and the periodic lines (steps/s, loss, ETA),
/// and logs the report.
pub fn train(o: &TrainOptions) -> Result<Report> {
    let bar = bar(
        o.steps as u64,
        "{prefix:>10} [{bar:30}] {pos}/{len} {msg} ({per_sec}, ETA {eta})",
    );
    bar.set_prefix("loading");
    let steps = o.steps;
    let periodic = Periodic::new();
    let on_event = |e: &Event| match e {
        Event::Loading { done, total } => {
            bar.set_length(*total as u64);
            bar.set_position(*done as u64);
        }
        Event::Features {
            done,
            total,
            cached,
        } => {
            bar.set_prefix("features");
            bar.set_length(*total as u64);
            bar.set_position(*done as u64);
            periodic.line(|| {
                format!("backbone features: {done} of {total} rows ({cached} from the cache)")
            });
            if done == total {
                tracing::info!("backbone features of {total} rows ready ({cached} from the cache)");
            }
        }
        Event::Warning(m) => tracing::warn!("{m}"),
        Event::Started { parameters, .. } => {
            bar.set_prefix("training");
            bar.set_length(steps as u64);
            bar.reset();
            tracing::info!("training {parameters} parameters for {steps} steps");
        }
        Event::Step {
            step,
            loss,
            elapsed,
            ..
        } => {
            bar.set_position(*step as u64);
            bar.set_message(format!("loss {loss:.4}"));
            let rate = *step as f64 / elapsed.max(1e-9);
            periodic.line(|| {
                format!(
                    "training step {step} of {steps}, loss {loss:.4}, {rate:.1} steps/s, ETA {:.0} s",
                    (steps - step) as f64 / rate.max(1e-9)
                )
            });
        }
        Event::Exporting => bar.set_prefix("exporting"),
        Event::Validating => bar.set_prefix("validating"),
    };
    let report = training::train(o, &on_event).context("training failed")?;
    bar.finish_and_clear();
    tracing::info!(
        "wrote {} ({} head, {} trajectories, {} examples; loss {:.4} -> {:.4}; \
         proposals on training observations: MAE {:.4} vs {:.4} for the mean action; \
         validated on {}; {:.0} s training, {:.0} s in all)",
        report.package.display(),
        report.head,
        report.trajectories,
        report.examples,
        report.first_loss,
        report.final_loss,
        report.proposal_mae,
        report.mean_action_mae,
        report.runtimes.join(", "),
        report.train_seconds,
        report.total_seconds
    );
    Ok(report)
}

/// Records the demonstrations `d` ([`crate::stages::record_demonstrations`]) with, on a
/// terminal, a bar of those kept so far (elsewhere the log's line per episode).
pub fn record_demonstrations_shown(
    d: &crate::stages::Demonstrations,
) -> Result<Vec<crate::stages::RecordedSet>> {
    let bar = bar(0, "{prefix} [{bar:30}] {pos}/{len} (ETA {eta})");
    let task = d.scene.task.name();
    let sets = crate::stages::record_demonstrations(d, &|set, kept, wanted| {
        bar.set_prefix(format!("{task} {set}"));
        bar.set_length(wanted);
        bar.set_position(kept);
    })?;
    bar.finish_and_clear();
    Ok(sets)
}

/// Runs the evaluation `ev` of what `spec` deploys ([`evaluate`]) with a bar of the episodes
/// (successes so far) and the periodic lines, and logs its summary.
pub fn evaluate_shown(ev: &Evaluation, spec: &WorkerSpec) -> Result<EvalSummary> {
    let bar = bar(
        ev.episodes,
        "{prefix} [{bar:30}] {pos}/{len} {msg} (ETA {eta})",
    );
    bar.set_prefix(format!("{} {}", ev.identity.task, ev.identity.plan));
    let periodic = Periodic::new();
    let summary = evaluate(
        ev,
        &|threads| open_worker(spec, threads),
        &mut |_, done, ok| {
            bar.set_position(done as u64);
            bar.set_message(format!("{ok}/{done} succeeded"));
            periodic.line(|| {
                format!(
                    "{} {}: {done} of {} episodes, {ok} succeeded",
                    ev.identity.task, ev.identity.plan, ev.episodes
                )
            });
        },
    )?;
    bar.finish_and_clear();
    tracing::info!(
        "{} {} ({}): success {}, operator time {:.1}% ({:.1} s per episode)",
        summary.task,
        summary.plan,
        summary.monitor,
        summary.success,
        100.0 * summary.operator_fraction,
        summary.operator_s
    );
    Ok(summary)
}

/// This process's command line as a reader would retype it, for the reports' "Command:" lines:
/// the program's file name rather than the path it was started by (a build directory), then
/// the arguments.
pub fn command_line() -> String {
    command_line_of(std::env::args())
}

/// [`command_line`] of `args` (the program first): arguments holding anything but letters,
/// digits and `-_./:=,+@%` are single-quoted.
pub fn command_line_of(args: impl IntoIterator<Item = String>) -> String {
    let mut args = args.into_iter();
    let program = args.next().map_or_else(
        || "autointervene".to_string(),
        |p| {
            std::path::Path::new(&p)
                .file_name()
                .map_or(p.clone(), |f| f.to_string_lossy().into_owned())
        },
    );
    let plain = |a: &str| {
        !a.is_empty()
            && a.chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_./:=,+@%".contains(c))
    };
    std::iter::once(program)
        .chain(args.map(|a| {
            if plain(&a) {
                a
            } else {
                format!("'{}'", a.replace('\'', "'\\''"))
            }
        }))
        .collect::<Vec<_>>()
        .join(" ")
}

#[cfg(test)]
mod command_line_tests {
    #[test]
    fn the_program_is_named_by_its_file_name_and_odd_arguments_are_quoted() {
        let args = [
            "/tmp/reltarget/release/autointervene",
            "sim",
            "demo",
            "--out",
            "/work/exp/a b",
            "--rounds",
            "3",
            "it's",
            "",
        ];
        assert_eq!(
            super::command_line_of(args.iter().map(|s| s.to_string())),
            "autointervene sim demo --out '/work/exp/a b' --rounds 3 'it'\\''s' ''"
        );
        assert_eq!(super::command_line_of(Vec::new()), "autointervene");
    }
}
