//! A self-contained HTML report of an evaluation (issue 12): the success table with 95 % Wilson
//! intervals and operator-control time, an optional handoff table, and for chosen rollouts the
//! monitor's timeline read from their recordings. Plots are inline SVG, camera frames inline
//! `data:` JPEGs; the page loads nothing from anywhere (no scripts, no external URLs).
//!
//! The evaluation commands (`autointervene sim eval`, `sim demo`, `sim handoff`) fill a
//! [`Report`] (serde, so it can also be written as JSON and rendered later) and call
//! [`write_html`]:
//!
//! ```no_run
//! use runtime::metrics::Rate;
//! use evaluation::report::{write_html, Condition, Report, RolloutRef, SuccessRow};
//! let report = Report {
//!     title: "Lidded Box Packing, ACT".into(),
//!     command: "autointervene sim demo --task lidded_box".into(),
//!     seeds: vec![0, 1, 2],
//!     notes: vec![],
//!     success: vec![SuccessRow {
//!         method: "AutoIntervene".into(),
//!         round: "R0".into(),
//!         head: "act".into(),
//!         task: "lidded_box".into(),
//!         condition: Condition::Perturbed,
//!         success: Rate::new(9, 25),
//!         operator_time_fraction: 0.12,
//!         operator_time_s: 4.1,
//!         control_data_s: None,
//!         by_perturbation: Default::default(),
//!     }],
//!     collections: vec![],
//!     handoff: None,
//!     rollouts: vec![RolloutRef { path: "out/rollouts/run-000003.mcap".into(), label: None }],
//! };
//! write_html(&report, std::path::Path::new("out/report.html")).unwrap();
//! ```
//!
//! The same as JSON ([`Report::from_json_file`]; `notes`, `success`, `handoff`, `rollouts`,
//! `control_data_s`, `by_perturbation` and `label` may be left out):
//!
//! ```json
//! {"title": "Lidded Box Packing, ACT", "command": "autointervene sim demo --task lidded_box",
//!  "seeds": [0, 1, 2],
//!  "success": [{"method": "AutoIntervene", "round": "R0", "head": "act", "task": "lidded_box",
//!               "condition": "perturbed",
//!               "success": {"successes": 9, "episodes": 25, "rate": 0.36,
//!                           "low": 0.2025, "high": 0.5548},
//!               "operator_time_fraction": 0.12, "operator_time_s": 4.1}],
//!  "handoff": [{"method": "LazyDAgger", "cut_in_recall": 0.8, "cut_in_precision": null,
//!               "cut_out_recall": null, "cut_out_precision": null,
//!               "false_trigger_rate": 0.1}],
//!  "rollouts": [{"path": "out/rollouts/run-000003.mcap"}]}
//! ```
//!
//! [`SuccessRow::from_recordings`] computes a row from a round's rollout recordings and
//! [`choose_rollout`] picks the rollout to draw.

mod svg;
pub mod timeline;

#[cfg(test)]
mod tests;

use robot::rig::Authority;
use runtime::metrics::Rate;
use runtime::recording::{Recording, RecordingError};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
pub use timeline::{frames_at, frames_at_steps, timeline, Timeline};

/// The evaluation condition of a success row.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Condition {
    /// No perturbation.
    Nominal,
    /// Under the task's perturbation.
    Perturbed,
    /// The deployment distribution: each episode drawn nominal or under one of the task's
    /// perturbations (`SuccessRow::by_perturbation` splits it).
    Mixed,
}

impl Condition {
    /// `nominal` or `perturbed`.
    pub fn as_str(self) -> &'static str {
        match self {
            Condition::Nominal => "nominal",
            Condition::Perturbed => "perturbed",
            Condition::Mixed => "mixed",
        }
    }
}

/// One row of the success table (the paper's main table): a method's unassisted success over
/// a round's rollouts, and how long the operator had control.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SuccessRow {
    /// `AutoIntervene`, `Additional Full Data`, `Human`, a baseline's name, ...
    pub method: String,
    /// Adaptation round label (`R0`, `R1`, ...); the success plots' x axis, in order of first
    /// appearance.
    pub round: String,
    /// Policy head (`act`, `diffusion`, `flow_matching`).
    pub head: String,
    /// Task name.
    pub task: String,
    /// Nominal or perturbed.
    pub condition: Condition,
    /// Successes over episodes with the 95 % Wilson interval.
    pub success: Rate,
    /// Mean fraction of episode time under operator control, in [0, 1].
    pub operator_time_fraction: f64,
    /// Mean seconds of operator control per episode.
    pub operator_time_s: f64,
    /// Recorded control-data seconds behind the evaluated policy, where the command counts
    /// them (the demonstrations' for the initial policy and Additional Full Data, the
    /// cumulative retained operator-control time for intervention methods); plotted per
    /// method when any row has it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control_data_s: Option<f64>,
    /// Success split by the perturbation drawn (`none` for nominal episodes), for
    /// [`Condition::Mixed`] rows.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub by_perturbation: BTreeMap<String, Rate>,
}

impl SuccessRow {
    /// The row of one method, round, head and condition from its rollouts' recordings (files,
    /// or directories of `*.mcap`): success from each `EpisodeEnd.outcome`; operator time from
    /// the `/step` authorities (the seconds of the operator's intervals, the last one to the
    /// episode's end, as [`Timeline::operator_seconds`]), averaged over episodes, and its
    /// fraction of each episode's length, averaged over episodes. The recordings must share
    /// one task.
    pub fn from_recordings<P: AsRef<Path>>(
        method: &str,
        round: &str,
        head: &str,
        condition: Condition,
        recordings: &[P],
    ) -> Result<SuccessRow, ReportError> {
        let paths = runtime::recording::expand_paths(recordings)?;
        let what = format!("{method} {round}");
        if paths.is_empty() {
            return Err(ReportError::Invalid {
                what,
                reason: "no recordings".into(),
            });
        }
        let mut task: Option<(String, PathBuf)> = None;
        let (mut successes, mut seconds, mut fraction) = (0u64, 0.0, 0.0);
        for path in &paths {
            let rec = Recording::open(path)?;
            let tl = timeline(&rec)?;
            match &task {
                None => task = Some((tl.task.clone(), path.clone())),
                Some((t, first)) if *t != tl.task => {
                    return Err(ReportError::Invalid {
                        what,
                        reason: format!(
                            "{} is task {:?} but {} is task {t:?}",
                            path.display(),
                            tl.task,
                            first.display()
                        ),
                    })
                }
                Some(_) => {}
            }
            successes += u64::from(tl.outcome.is_success());
            let s = tl.operator_seconds();
            seconds += s;
            if tl.duration > 0.0 {
                fraction += (s / tl.duration).clamp(0.0, 1.0);
            }
        }
        let n = paths.len() as u64;
        Ok(SuccessRow {
            method: method.into(),
            round: round.into(),
            head: head.into(),
            task: task.map(|t| t.0).unwrap_or_default(),
            condition,
            success: Rate::new(successes, n),
            operator_time_fraction: fraction / n as f64,
            operator_time_s: seconds / n as f64,
            control_data_s: None,
            by_perturbation: BTreeMap::new(),
        })
    }
}

/// One row of the handoff table (the paper's controlled protocol): recall and precision of
/// cut-ins and cut-outs against the simulator's ground truth. `None` where the denominator is
/// empty (rendered `N/A`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandoffRow {
    /// Monitor name (`AutoIntervene`, `LazyDAgger`, `RND-DAgger (W_rec = 5)`, ablations).
    pub method: String,
    /// Cut-in recall.
    pub cut_in_recall: Option<f64>,
    /// Cut-in precision.
    pub cut_in_precision: Option<f64>,
    /// Cut-out recall.
    pub cut_out_recall: Option<f64>,
    /// Cut-out precision.
    pub cut_out_precision: Option<f64>,
    /// False-trigger rate (`None`: no rollouts to count over).
    pub false_trigger_rate: Option<f64>,
}

/// A rollout whose timeline the report draws.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutRef {
    /// Its recording (MCAP), read when the report is rendered.
    pub path: PathBuf,
    /// A heading (default: task, episode, seed and outcome from the recording).
    #[serde(default)]
    pub label: Option<String>,
}

/// What a report shows. Everything is rendered in the order given. `Default` is an empty
/// report (`Report { title, command, seeds, ..Default::default() }`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Report {
    /// Page title.
    pub title: String,
    /// The exact command line that produced the numbers.
    pub command: String,
    /// The seeds used.
    pub seeds: Vec<u64>,
    /// Free paragraphs (machine, date, remarks).
    #[serde(default)]
    pub notes: Vec<String>,
    /// The success table.
    #[serde(default)]
    pub success: Vec<SuccessRow>,
    /// The collection rounds: per method and round, the assisted rollouts whose operator
    /// segments trained that round (their success and how long the operator had control).
    /// Unassisted evaluations have no operator time; this is the operator time that a
    /// collection costs, plotted per round.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub collections: Vec<SuccessRow>,
    /// The handoff table (`sim handoff`).
    #[serde(default)]
    pub handoff: Option<Vec<HandoffRow>>,
    /// Rollouts to draw.
    #[serde(default)]
    pub rollouts: Vec<RolloutRef>,
}

impl Report {
    /// Reads a report description from a JSON file (a regular file).
    pub fn from_json_file(path: &Path) -> Result<Report, ReportError> {
        let file = fileio::open_input(path).map_err(|source| ReportError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let report: Report =
            serde_json::from_reader(std::io::BufReader::new(file)).map_err(|e| {
                ReportError::Invalid {
                    what: path.display().to_string(),
                    reason: e.to_string(),
                }
            })?;
        report.check()?;
        Ok(report)
    }

    /// Refuses values a table or plot could only show wrongly: a non-finite or out-of-range
    /// rate or fraction, negative seconds, a `Rate` whose numbers disagree.
    pub fn check(&self) -> Result<(), ReportError> {
        let invalid = |what: String, reason: String| Err(ReportError::Invalid { what, reason });
        let unit = |v: f64| v.is_finite() && (0.0..=1.0).contains(&v);
        let check_rate = |what: &str, r: &Rate| -> Result<(), ReportError> {
            if r.successes > r.episodes {
                return invalid(
                    what.into(),
                    format!("{} successes of {} episodes", r.successes, r.episodes),
                );
            }
            if !(unit(r.rate) && unit(r.low) && unit(r.high) && r.low <= r.rate && r.rate <= r.high)
            {
                return invalid(
                    what.into(),
                    format!(
                        "rate {} with interval [{}, {}] (need 0 <= low <= rate <= high <= 1)",
                        r.rate, r.low, r.high
                    ),
                );
            }
            Ok(())
        };
        let tables = [
            ("success", &self.success),
            ("collection", &self.collections),
        ];
        for (i, (table, row)) in tables
            .into_iter()
            .flat_map(|(t, rows)| rows.iter().enumerate().map(move |(i, r)| (i, (t, r))))
        {
            let what = format!("{table} row {i} ({} {})", row.method, row.round);
            check_rate(&what, &row.success)?;
            for (kind, r) in &row.by_perturbation {
                check_rate(&format!("{what}, perturbation {kind:?}"), r)?;
            }
            if let Some(c) = row.control_data_s {
                if !(c.is_finite() && c >= 0.0) {
                    return invalid(what, format!("control_data_s {c} is not >= 0"));
                }
            }
            if !unit(row.operator_time_fraction) {
                return invalid(
                    what,
                    format!(
                        "operator_time_fraction {} is not in [0, 1]",
                        row.operator_time_fraction
                    ),
                );
            }
            if !(row.operator_time_s.is_finite() && row.operator_time_s >= 0.0) {
                return invalid(
                    what,
                    format!("operator_time_s {} is not >= 0", row.operator_time_s),
                );
            }
        }
        for (i, row) in self.handoff.iter().flatten().enumerate() {
            for (name, v) in [
                ("cut_in_recall", row.cut_in_recall),
                ("cut_in_precision", row.cut_in_precision),
                ("cut_out_recall", row.cut_out_recall),
                ("cut_out_precision", row.cut_out_precision),
                ("false_trigger_rate", row.false_trigger_rate),
            ] {
                if let Some(v) = v {
                    if !unit(v) {
                        return invalid(
                            format!("handoff row {i} ({})", row.method),
                            format!("{name} {v} is not in [0, 1]"),
                        );
                    }
                }
            }
        }
        Ok(())
    }
}

/// Why a report could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// A value of the report description.
    #[error("report: {what}: {reason}")]
    Invalid {
        /// Which row or file.
        what: String,
        /// What is wrong.
        reason: String,
    },
    /// A rollout's recording could not be read.
    #[error("report: {0}")]
    Open(#[from] RecordingError),
    /// A rollout's recording holds something the report cannot draw.
    #[error("report: recording {path}: {reason}")]
    Recording {
        /// The file.
        path: String,
        /// What.
        reason: String,
    },
    /// Reading the description or writing the page.
    #[error("report: {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
}

/// Element ids of the page, for tests and for anyone who scripts over a report.
pub mod ids {
    /// The success table.
    pub const SUCCESS_TABLE: &str = "success-table";
    /// The handoff table.
    pub const HANDOFF_TABLE: &str = "handoff-table";
    /// Success plot of group `g` (one group per task, head and condition).
    pub fn success_plot(g: usize) -> String {
        format!("success-plot-{g}")
    }
    /// Operator-time plot of group `g` (only where a row has operator time).
    pub fn operator_plot(g: usize) -> String {
        format!("operator-plot-{g}")
    }
    /// The collections' table.
    pub const COLLECTION_TABLE: &str = "collection-table";
    /// Operator-time plot of the collections of group `g` (one group per task and head).
    pub fn collection_operator_plot(g: usize) -> String {
        format!("collection-operator-plot-{g}")
    }
    /// Control-data plot of group `g` (only where a row has `control_data_s`).
    pub fn control_plot(g: usize) -> String {
        format!("control-plot-{g}")
    }
    /// Timeline (`s`, `r_bar`, thresholds, shading, switches, world events) of rollout `r`.
    pub fn timeline_plot(r: usize) -> String {
        format!("timeline-plot-{r}")
    }
    /// Reference strip of rollout `r`.
    pub fn references_plot(r: usize) -> String {
        format!("references-plot-{r}")
    }
    /// Camera frames at switch `k` of rollout `r`.
    pub fn switch_frames(r: usize, k: usize) -> String {
        format!("switch-frames-{r}-{k}")
    }
}

/// At most this many switches of a rollout get camera frames (the handoff protocol stops at
/// five cycles, ten switches).
pub const MAX_SWITCH_FRAMES: usize = 16;

/// Frames narrower than this are shown enlarged by an integer factor.
const MIN_SHOWN_WIDTH: usize = 96;

/// Standard base64 (RFC 4648, with padding).
pub fn base64(data: &[u8]) -> String {
    const ABC: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(data.len().div_ceil(3) * 4);
    for chunk in data.chunks(3) {
        let b = [
            chunk[0],
            chunk.get(1).copied().unwrap_or(0),
            chunk.get(2).copied().unwrap_or(0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for k in 0..4 {
            if k <= chunk.len() {
                out.push(ABC[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

use svg::esc;

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or_else(|| "N/A".into(), |v| format!("{v:.2}"))
}

fn outcome_name(o: robot::operator::Outcome) -> &'static str {
    use robot::operator::Outcome;
    match o {
        Outcome::Success => "success",
        Outcome::Failure => "failure",
        Outcome::Timeout => "timeout",
        Outcome::Aborted => "aborted",
    }
}

fn authority_name(a: Authority) -> &'static str {
    match a {
        Authority::Policy => "policy",
        Authority::Operator => "operator",
    }
}

const STYLE: &str = "body{font-family:sans-serif;margin:24px;color:#222;background:#fff}\
table{border-collapse:collapse;margin:8px 0 16px}th,td{border:1px solid #bbb;padding:3px 8px;\
font-size:13px;text-align:left}th{background:#f0f0f0}td.num{text-align:right}\
pre{background:#f6f6f6;padding:8px;white-space:pre-wrap}svg.plot{display:block;margin:8px 0}\
.plots{display:flex;flex-wrap:wrap;gap:8px}figure{display:inline-block;margin:4px 12px 8px 0}\
figure img{margin-right:4px;border:1px solid #999;image-rendering:pixelated}figcaption{font-size:12px}";

/// The page as a string (what [`write_html`] writes). Opens each rollout's recording.
pub fn render_html(report: &Report) -> Result<String, ReportError> {
    report.check()?;
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title><style>{STYLE}</style></head><body>\n<h1>{}</h1>\n",
        esc(&report.title),
        esc(&report.title)
    );
    let seeds: Vec<String> = report.seeds.iter().map(u64::to_string).collect();
    let _ = writeln!(
        h,
        "<p>Command:</p><pre id=\"command\">{}</pre><p id=\"seeds\">Seeds: {}</p>",
        esc(&report.command),
        if seeds.is_empty() {
            "none".to_string()
        } else {
            esc(&seeds.join(", "))
        }
    );
    for n in &report.notes {
        let _ = writeln!(h, "<p class=\"note\">{}</p>", esc(n));
    }
    success_section(&mut h, &report.success);
    if !report.collections.is_empty() {
        collections_section(&mut h, &report.collections);
    }
    if let Some(rows) = &report.handoff {
        handoff_section(&mut h, rows);
    }
    for (r, rollout) in report.rollouts.iter().enumerate() {
        rollout_section(&mut h, r, rollout)?;
    }
    h.push_str("</body></html>\n");
    Ok(h)
}

/// Renders the report and writes it to `path` whole or not at all (temp + rename; only a
/// regular file is replaced).
pub fn write_html(report: &Report, path: &Path) -> Result<(), ReportError> {
    let page = relative_to(
        &render_html(report)?,
        path.parent().unwrap_or(Path::new("")),
    );
    fileio::write_atomic(path, page.as_bytes()).map_err(|source| ReportError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// `page` with the paths under `dir` (the report's folder, as given and absolute) written
/// relative to it, so that a report names the files of its run the same on every machine:
/// `DIR/r0/policy` becomes `r0/policy` and `DIR` itself `.`. Other paths are left as they are.
fn relative_to(page: &str, dir: &Path) -> String {
    let mut out = page.to_string();
    let mut forms = Vec::new();
    if let Ok(abs) = std::path::absolute(dir) {
        forms.push(abs.display().to_string());
    }
    if let Ok(real) = dir.canonicalize() {
        forms.push(real.display().to_string());
    }
    let given = dir.display().to_string();
    if !given.is_empty() && given != "." {
        forms.push(given);
    }
    // Longest first: an absolute form contains the relative one.
    forms.sort_by_key(|f| std::cmp::Reverse(f.len()));
    forms.dedup();
    for f in forms.iter().filter(|f| f.len() > 1) {
        let f = esc(f);
        out = out.replace(&format!("{f}/"), "");
        // The folder itself, where it ends a path (not a longer name that starts with it).
        for end in [" ", "<", "\"", "'", ")", ",", "&"] {
            out = out.replace(&format!("{f}{end}"), &format!(".{end}"));
        }
    }
    out
}

/// The rollout most worth drawing among `recordings` (files, or directories of `*.mcap`): the
/// first with a cut-in by the monitor followed by a cut-out by the monitor (a whole handoff
/// cycle), else the one with the most switches (the first of equals), else the first; `None`
/// for no recordings.
pub fn choose_rollout<P: AsRef<Path>>(recordings: &[P]) -> Result<Option<PathBuf>, ReportError> {
    let mut best: Option<(usize, PathBuf)> = None;
    for path in runtime::recording::expand_paths(recordings)? {
        let tl = timeline(&Recording::open(&path)?)?;
        let by_monitor = |to: Authority| {
            tl.switches
                .iter()
                .position(|s| s.to == to && s.cause == "monitor")
        };
        if let Some(cut_in) = by_monitor(Authority::Operator) {
            let cycle = tl.switches[cut_in..]
                .iter()
                .any(|s| s.to == Authority::Policy && s.cause == "monitor");
            if cycle {
                return Ok(Some(path));
            }
        }
        if best.as_ref().is_none_or(|(n, _)| tl.switches.len() > *n) {
            best = Some((tl.switches.len(), path));
        }
    }
    Ok(best.map(|(_, p)| p))
}

/// Distinct values in order of first appearance.
fn ordered<'a>(values: impl Iterator<Item = &'a str>) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for v in values {
        if !out.iter().any(|o| o == v) {
            out.push(v.to_string());
        }
    }
    out
}

/// Distinct keys in order of first appearance (the plot groups).
fn distinct<K: PartialEq>(keys: impl Iterator<Item = K>) -> Vec<K> {
    let mut out: Vec<K> = Vec::new();
    for k in keys {
        if !out.contains(&k) {
            out.push(k);
        }
    }
    out
}

/// A success or collection row's cells: method, round, head, task, (condition,) success, its
/// interval, successes / episodes, operator time as a share and in seconds.
fn row_cells(row: &SuccessRow, condition: bool) -> String {
    let r = &row.success;
    let condition = if condition {
        format!("<td>{}</td>", row.condition.as_str())
    } else {
        String::new()
    };
    format!(
        "<td>{}</td><td>{}</td><td>{}</td><td>{}</td>{condition}<td class=\"num\">{:.2}</td><td class=\"num\">[{:.2}, {:.2}]</td><td class=\"num\">{}/{}</td><td class=\"num\">{:.1} %</td><td class=\"num\">{:.2}</td>",
        esc(&row.method),
        esc(&row.round),
        esc(&row.head),
        esc(&row.task),
        r.rate,
        r.low,
        r.high,
        r.successes,
        r.episodes,
        row.operator_time_fraction * 100.0,
        row.operator_time_s
    )
}

fn success_section(h: &mut String, rows: &[SuccessRow]) {
    h.push_str("<h2>Success</h2>\n");
    if rows.is_empty() {
        h.push_str("<p>No success rows.</p>\n");
        return;
    }
    let control = rows.iter().any(|r| r.control_data_s.is_some());
    let split = rows.iter().any(|r| !r.by_perturbation.is_empty());
    let _ = writeln!(
        h,
        "<table id=\"{}\"><tr><th>method</th><th>round</th><th>head</th><th>task</th><th>condition</th><th>success</th><th>95 % Wilson</th><th>successes / episodes</th><th>operator time</th><th>operator s</th>{}{}</tr>",
        ids::SUCCESS_TABLE,
        if control { "<th>control data s</th>" } else { "" },
        if split { "<th>by perturbation</th>" } else { "" }
    );
    for row in rows {
        let mut extra = String::new();
        if control {
            let _ = write!(
                extra,
                "<td class=\"num\">{}</td>",
                row.control_data_s
                    .map_or_else(|| "N/A".into(), |c| format!("{c:.1}"))
            );
        }
        if split {
            let parts: Vec<String> = row
                .by_perturbation
                .iter()
                .map(|(k, r)| format!("{}: {r}", esc(k)))
                .collect();
            let _ = write!(extra, "<td>{}</td>", parts.join("<br>"));
        }
        let _ = writeln!(h, "<tr>{}{extra}</tr>", row_cells(row, true));
    }
    h.push_str("</table>\n");
    let methods = ordered(rows.iter().map(|r| r.method.as_str()));
    let groups = distinct(
        rows.iter()
            .map(|r| (r.task.clone(), r.head.clone(), r.condition)),
    );
    for (g, (task, head, condition)) in groups.iter().enumerate() {
        let mine: Vec<&SuccessRow> = rows
            .iter()
            .filter(|r| &r.task == task && &r.head == head && r.condition == *condition)
            .collect();
        let rounds = ordered(mine.iter().map(|r| r.round.as_str()));
        let title = svg::group_title(task, head, *condition);
        h.push_str("<div class=\"plots\">");
        h.push_str(&svg::success_plot(
            &ids::success_plot(g),
            &format!("Success: {title}"),
            &mine,
            &methods,
            &rounds,
        ));
        // Unassisted evaluations have no operator time: their plot would be empty bars (the
        // collections' operator time is plotted in their own section).
        if mine.iter().any(|r| r.operator_time_s > 0.0) {
            h.push_str(&svg::operator_plot(
                &ids::operator_plot(g),
                &format!("Operator time: {title}"),
                &mine,
                &methods,
                &rounds,
            ));
        }
        if mine.iter().any(|r| r.control_data_s.is_some()) {
            h.push_str(&svg::control_plot(
                &ids::control_plot(g),
                &format!("Control data: {title}"),
                &mine,
                &methods,
                &rounds,
            ));
        }
        h.push_str("</div>\n");
    }
}

/// The collection rounds: a table (method, round, task, assisted success, operator time) and,
/// per task and head, the operator time of each round's collection.
fn collections_section(h: &mut String, rows: &[SuccessRow]) {
    let _ = writeln!(
        h,
        "<h2>Collections</h2>\n<p>The assisted rollouts whose operator segments trained each round \
         (round R<i>k</i>: the collection that R<i>k</i> was trained on), with the operator's \
         share of their time.</p>\n<table id=\"{}\"><tr><th>method</th><th>round</th><th>head</th><th>task</th><th>assisted success</th><th>95 % Wilson</th><th>successes / episodes</th><th>operator time</th><th>operator s per episode</th></tr>",
        ids::COLLECTION_TABLE
    );
    for row in rows {
        let _ = writeln!(h, "<tr>{}</tr>", row_cells(row, false));
    }
    h.push_str("</table>\n");
    let methods = ordered(rows.iter().map(|r| r.method.as_str()));
    let groups = distinct(rows.iter().map(|r| (r.task.clone(), r.head.clone())));
    for (g, (task, head)) in groups.iter().enumerate() {
        let mine: Vec<&SuccessRow> = rows
            .iter()
            .filter(|r| &r.task == task && &r.head == head)
            .collect();
        let rounds = ordered(mine.iter().map(|r| r.round.as_str()));
        h.push_str("<div class=\"plots\">");
        h.push_str(&svg::operator_plot(
            &ids::collection_operator_plot(g),
            &format!("Operator time of the collections: {task}, {head}"),
            &mine,
            &methods,
            &rounds,
        ));
        h.push_str("</div>\n");
    }
}

fn handoff_section(h: &mut String, rows: &[HandoffRow]) {
    let _ = write!(
        h,
        "<h2>Handoff</h2>\n<table id=\"{}\"><tr><th>method</th><th>cut-in recall</th><th>cut-in precision</th><th>cut-out recall</th><th>cut-out precision</th><th>false-trigger rate</th></tr>\n",
        ids::HANDOFF_TABLE
    );
    for row in rows {
        let _ = writeln!(
            h,
            "<tr><td>{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td></tr>",
            esc(&row.method),
            fmt_opt(row.cut_in_recall),
            fmt_opt(row.cut_in_precision),
            fmt_opt(row.cut_out_recall),
            fmt_opt(row.cut_out_precision),
            fmt_opt(row.false_trigger_rate)
        );
    }
    h.push_str("</table>\n");
}

fn rollout_section(h: &mut String, r: usize, rollout: &RolloutRef) -> Result<(), ReportError> {
    let rec = Recording::open(&rollout.path)?;
    let tl = timeline(&rec)?;
    let heading = rollout.label.clone().unwrap_or_else(|| {
        format!(
            "Rollout: {} episode {}{} ({})",
            tl.task,
            tl.episode,
            tl.seed.map_or_else(String::new, |s| format!(", seed {s}")),
            outcome_name(tl.outcome)
        )
    });
    let cut_ins = tl
        .switches
        .iter()
        .filter(|s| s.to == Authority::Operator)
        .count();
    let _ = write!(
        h,
        "<h2>{}</h2>\n<p class=\"rollout-summary\">{} &middot; {} steps, {:.2} s, operator {:.2} s &middot; {} evaluations &middot; switches to the operator: {}, back to the policy: {}</p>\n",
        esc(&heading),
        esc(&rollout.path.display().to_string()),
        tl.steps,
        tl.duration,
        tl.operator_seconds(),
        tl.evaluations.len(),
        cut_ins,
        tl.switches.len() - cut_ins
    );
    // What was deployed, as the recording names it.
    let id = |i: &Option<runtime::record::Identity>| {
        i.as_ref().map_or_else(
            || "none".to_string(),
            |i| format!("{} ({})", esc(&i.path), esc(&i.hash)),
        )
    };
    let thresholds = rec.start.thresholds.map_or_else(
        || "not recorded".to_string(),
        |t| {
            format!(
                "policy theta_s {:.4}, theta_r {:.4}; operator theta_s {:.4}, theta_r {:.4}",
                t.policy.visual_support,
                t.policy.action_risk,
                t.operator.visual_support,
                t.operator.action_risk
            )
        },
    );
    let _ = writeln!(
        h,
        "<p class=\"rollout-identity\">policy {} &middot; memory {} &middot; thresholds: {}</p>",
        id(&rec.start.policy),
        id(&rec.start.memory),
        thresholds
    );
    h.push_str(&svg::timeline_plot(
        &ids::timeline_plot(r),
        "Visual support and smoothed risk against their thresholds",
        &tl,
    ));
    h.push_str(&svg::references_plot(
        &ids::references_plot(r),
        "Top retrieved reference (trajectory, u)",
        &tl,
    ));
    if !tl.switches.is_empty() {
        h.push_str("<h3>Camera frames at each switch</h3>\n<div class=\"switch-frames\">");
    }
    let shown: Vec<&timeline::Switch> = tl.switches.iter().take(MAX_SWITCH_FRAMES).collect();
    let frames = frames_at_steps(&rec, &shown.iter().map(|s| s.step).collect::<Vec<_>>())?;
    for (k, (sw, frames)) in shown.iter().zip(frames).enumerate() {
        let Some(frames) = frames else {
            continue;
        };
        let _ = write!(h, "<figure id=\"{}\">", ids::switch_frames(r, k));
        for im in &frames.images {
            // Small frames are shown enlarged by an integer factor (pixels stay square).
            let scale = MIN_SHOWN_WIDTH.div_ceil(im.width.max(1)).max(1);
            let _ = write!(
                h,
                "<img src=\"data:image/jpeg;base64,{}\" width=\"{}\" height=\"{}\" alt=\"{}\" title=\"{}\">",
                base64(&im.jpeg),
                im.width * scale,
                im.height * scale,
                esc(&im.camera),
                esc(&im.camera)
            );
        }
        let _ = write!(
            h,
            "<figcaption>{:.2} s, step {}: to the {} ({})</figcaption></figure>",
            sw.time,
            frames.step,
            authority_name(sw.to),
            esc(&sw.cause)
        );
    }
    if tl.switches.len() > MAX_SWITCH_FRAMES {
        let _ = write!(
            h,
            "<p>{} more switches without frames.</p>",
            tl.switches.len() - MAX_SWITCH_FRAMES
        );
    }
    if !tl.switches.is_empty() {
        h.push_str("</div>\n");
    }
    Ok(())
}
