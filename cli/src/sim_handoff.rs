//! `autointervene sim handoff`: the paper's controlled handoff protocol (its Q4 section) on the
//! simulated rig. Every method deploys the same policy package on the same episodes: N
//! rollouts under the perturbation (default: Lidded Box Packing, the 5 cm box shift while the
//! lid is being opened) and N nominal ones, each ending at completion, the time limit (60 s)
//! or the fifth handoff cycle; the scripted expert is the operator. The metrics come from
//! each recording's authority changes and the world's ground truth (`runtime::handoff`).
//! With `--window-ablation`, AutoIntervene with and without window updates under the lowered
//! object as well. Wiring only: the rollouts are `sim eval` runs into DIR/METHOD-CONDITION.

use anyhow::{bail, Context as _, Result};
use clap::Args;
use runtime::handoff::{self, HandoffMetrics, RolloutHandoff};
use runtime::recording::{expand_paths, Recording};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// `sim handoff`
#[derive(Debug, Args)]
pub struct HandoffArgs {
    /// Task.
    #[arg(long, default_value = "lidded_box_packing")]
    pub task: String,
    /// The perturbation of the perturbed rollouts.
    #[arg(long, default_value = "box_shift")]
    pub perturbation: String,
    /// Rollouts per method and condition.
    #[arg(long, default_value_t = 10)]
    pub rollouts: u64,
    /// Base seed (the same episodes for every method).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// First episode index.
    #[arg(long, default_value_t = 400_000)]
    pub first_episode: u64,
    /// Camera width.
    #[arg(long, default_value_t = 320)]
    pub width: usize,
    /// Camera height.
    #[arg(long, default_value_t = 240)]
    pub height: usize,
    /// The policy package.
    #[arg(long, value_name = "PKG")]
    pub policy: PathBuf,
    /// Its memory.
    #[arg(long, value_name = "MEM")]
    pub memory: PathBuf,
    /// Its thresholds.
    #[arg(long, value_name = "THRESH.json")]
    pub thresholds: PathBuf,
    /// Deployment config (engine tables and [runtime]); the protocol sets time_limit_s = 60
    /// and max_handoff_cycles = 5 unless the file sets them, and capture = "on_demand" (the
    /// metrics read the authority and the world events only) unless it sets capture.
    #[arg(long, value_name = "CFG")]
    pub config: PathBuf,
    /// A fitted LazyDAgger (`baseline fit --kind lazydagger`); without it LazyDAgger is left
    /// out.
    #[arg(long, value_name = "FILE")]
    pub lazydagger: Option<PathBuf>,
    /// A fitted RND-DAgger (`baseline fit --kind rnd`), run with W_rec = 5 and 30; without it
    /// RND-DAgger is left out.
    #[arg(long, value_name = "FILE")]
    pub rnd: Option<PathBuf>,
    /// Leave out the "Human" observer.
    #[arg(long)]
    pub no_human: bool,
    /// Also AutoIntervene with and without window updates under the lowered object.
    #[arg(long)]
    pub window_ablation: bool,
    /// The output folder (resumable).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Rollouts run at once (`sim eval --jobs`; default: one per core); results do not
    /// depend on it.
    #[arg(long)]
    pub jobs: Option<usize>,
}

/// One method of the table: its name and the `sim eval` options that deploy it.
struct Method {
    name: String,
    slug: String,
    options: Vec<String>,
}

fn method(name: &str, slug: &str, options: &[&str]) -> Method {
    Method {
        name: name.into(),
        slug: slug.into(),
        options: options.iter().map(|s| s.to_string()).collect(),
    }
}

/// One row of `handoff.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HandoffResult {
    /// The method.
    pub method: String,
    /// The perturbation of its perturbed rollouts.
    pub perturbation: String,
    /// The metrics.
    pub metrics: HandoffMetrics,
    /// Per perturbed rollout: its recording and tally.
    pub rollouts: Vec<(String, RolloutHandoff)>,
    /// Task success and operator time per condition (the perturbed rollouts first), from
    /// each condition's `sim eval` summary.
    #[serde(default)]
    pub success: Vec<ConditionSuccess>,
}

/// Task success and operator time of one method's rollouts under one condition.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ConditionSuccess {
    /// `perturbed` or `nominal`.
    pub condition: String,
    /// Successes with the 95 % Wilson interval.
    pub success: runtime::metrics::Rate,
    /// Mean fraction of steps under operator authority.
    pub operator_fraction: f64,
    /// Mean seconds under operator authority per rollout.
    pub operator_s: f64,
}

fn condition_success(dir: &Path, condition: &str) -> Result<ConditionSuccess> {
    let sum = evaluation::EvalSummary::load(&dir.join("summary.json"))?;
    Ok(ConditionSuccess {
        condition: condition.into(),
        success: sum.success,
        operator_fraction: sum.operator_fraction,
        operator_s: sum.operator_s,
    })
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

fn tallies(dir: &Path) -> Result<Vec<(String, RolloutHandoff)>> {
    let mut out = Vec::new();
    for p in expand_paths(std::slice::from_ref(&dir.to_path_buf()))? {
        let rec = Recording::open(&p)?;
        let t = handoff::rollout(
            &rec.authority,
            &rec.world,
            rec.end.time,
            rec.end.outcome.is_success(),
            handoff::GRACE,
        );
        out.push((s(&p), t));
    }
    Ok(out)
}

fn fmt(v: Option<f64>) -> String {
    v.map_or("N/A".into(), |x| format!("{x:.2}"))
}

/// The table as Markdown.
pub fn markdown(rows: &[HandoffResult]) -> String {
    let mut out = String::from(
        "| method | perturbation | cut-in recall | cut-in precision | cut-out recall | cut-out precision | false-trigger rate | V/M/E in | V/M/E out |\n\
         | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for r in rows {
        let m = &r.metrics;
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {}/{}/{} | {}/{}/{} |\n",
            r.method,
            r.perturbation,
            fmt(m.cut_in_recall),
            fmt(m.cut_in_precision),
            fmt(m.cut_out_recall),
            fmt(m.cut_out_precision),
            fmt(m.false_trigger_rate),
            m.cut_in.valid,
            m.cut_in.missed,
            m.cut_in.extra,
            m.cut_out.valid,
            m.cut_out.missed,
            m.cut_out.extra,
        ));
    }
    out
}

/// Task success and operator time per method and condition, as Markdown.
pub fn success_markdown(rows: &[HandoffResult]) -> String {
    let mut out = String::from(
        "| method | condition | success [95% Wilson] (successes/rollouts) | operator time | operator s per rollout |\n\
         | --- | --- | --- | --- | --- |\n",
    );
    for r in rows {
        for c in &r.success {
            out.push_str(&format!(
                "| {} | {} | {} | {:.1}% | {:.2} |\n",
                r.method,
                if c.condition == "perturbed" {
                    format!("perturbed ({})", r.perturbation)
                } else {
                    c.condition.clone()
                },
                c.success,
                100.0 * c.operator_fraction,
                c.operator_s
            ));
        }
    }
    out
}

/// Runs `sim handoff`.
pub fn run(a: HandoffArgs) -> Result<()> {
    if a.rollouts == 0 {
        bail!("--rollouts must be at least 1");
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    // The protocol's limits on top of the given config.
    let text = fileio::read_input_to_string(&a.config)
        .with_context(|| format!("reading {}", a.config.display()))?;
    let mut table: toml::Table = text
        .parse()
        .with_context(|| format!("{}: not TOML", a.config.display()))?;
    let rt = table
        .entry("runtime")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    let Some(rt) = rt.as_table_mut() else {
        bail!("{}: [runtime] must be a table", a.config.display());
    };
    rt.entry("time_limit_s").or_insert(toml::Value::Float(60.0));
    rt.entry("max_handoff_cycles")
        .or_insert(toml::Value::Integer(5));
    // The metrics read the authority and the simulator's events only. The report's switch
    // frames stay real: a monitor's switch follows an evaluation, whose frames are recorded;
    // a fault's switch shows the last frames captured before it.
    rt.entry("capture")
        .or_insert(toml::Value::String("on_demand".into()));
    let cfg = a.out.join("deploy.toml");
    crate::stage2::write_atomic(&cfg, toml::to_string(&table)?.as_bytes())?;

    let mut methods = vec![
        method(
            "AutoIntervene",
            "autointervene",
            &["--monitor", "autointervene"],
        ),
        method(
            "w/o visual support",
            "no-visual-support",
            &[
                "--monitor",
                "autointervene",
                "--ablation",
                "no_visual_support",
            ],
        ),
        method(
            "w/o action risk",
            "no-action-risk",
            &["--monitor", "autointervene", "--ablation", "no_action_risk"],
        ),
    ];
    let lazy;
    if let Some(f) = &a.lazydagger {
        lazy = s(f);
        methods.push(method(
            "LazyDAgger",
            "lazydagger",
            &["--monitor", "lazydagger", "--baseline", &lazy],
        ));
    }
    let rnd;
    if let Some(f) = &a.rnd {
        rnd = s(f);
        for w in ["5", "30"] {
            methods.push(method(
                &format!("RND-DAgger (W_rec = {w})"),
                &format!("rnd-w{w}"),
                &["--monitor", "rnd", "--baseline", &rnd, "--dwell", w],
            ));
        }
    }
    if !a.no_human {
        methods.push(method("Human", "human", &["--monitor", "human"]));
    }
    let mut runs: Vec<(Method, String)> = methods
        .into_iter()
        .map(|m| (m, a.perturbation.clone()))
        .collect();
    if a.window_ablation {
        runs.push((
            method(
                "AutoIntervene (lowered object)",
                "autointervene-lowered",
                &["--monitor", "autointervene"],
            ),
            "lowered_object".into(),
        ));
        runs.push((
            method(
                "w/o window updates (lowered object)",
                "no-window-updates-lowered",
                &[
                    "--monitor",
                    "autointervene",
                    "--ablation",
                    "no_window_updates",
                ],
            ),
            "lowered_object".into(),
        ));
    }

    let mut rows = Vec::new();
    for (m, perturbation) in &runs {
        let mut dirs = Vec::new();
        // The window-update ablation is measured on perturbed rollouts only (its recall).
        let conditions: &[&str] = if m.slug.ends_with("-lowered") {
            &[perturbation.as_str()]
        } else {
            &[perturbation.as_str(), "none"]
        };
        for cond in conditions {
            let dir = a.out.join(format!(
                "{}-{}",
                m.slug,
                if *cond == "none" {
                    "nominal"
                } else {
                    "perturbed"
                }
            ));
            let mut argv: Vec<String> = [
                "sim",
                "eval",
                "--task",
                &a.task,
                "--seed",
                &a.seed.to_string(),
                "--width",
                &a.width.to_string(),
                "--height",
                &a.height.to_string(),
                "--perturbation",
                cond,
                "--episodes",
                &a.rollouts.to_string(),
                "--first-episode",
                &a.first_episode.to_string(),
                "--jobs",
                &a.jobs
                    .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
                    .to_string(),
                "--policy",
                &s(&a.policy),
                "--memory",
                &s(&a.memory),
                "--thresholds",
                &s(&a.thresholds),
                "--config",
                &s(&cfg),
                "--out",
                &s(&dir),
            ]
            .iter()
            .map(|x| x.to_string())
            .collect();
            argv.extend(m.options.iter().cloned());
            if !dir.join("summary.json").exists() {
                tracing::info!("[{} {cond}] autointervene {}", m.name, argv.join(" "));
                crate::dispatch(&argv).with_context(|| format!("{} {cond}", m.name))?;
            }
            dirs.push(dir);
        }
        let perturbed = tallies(&dirs[0])?;
        let nominal = match dirs.get(1) {
            Some(d) => tallies(d)?,
            None => Vec::new(),
        };
        let mut success = vec![condition_success(&dirs[0], "perturbed")?];
        if let Some(d) = dirs.get(1) {
            success.push(condition_success(d, "nominal")?);
        }
        let p: Vec<RolloutHandoff> = perturbed.iter().map(|(_, t)| *t).collect();
        let n: Vec<RolloutHandoff> = nominal.iter().map(|(_, t)| *t).collect();
        rows.push(HandoffResult {
            method: m.name.clone(),
            perturbation: perturbation.clone(),
            metrics: handoff::aggregate(&p, &n),
            rollouts: perturbed,
            success,
        });
        write(&a, &rows)?;
    }
    println!("{}\n{}", markdown(&rows), success_markdown(&rows));
    Ok(())
}

fn write(a: &HandoffArgs, rows: &[HandoffResult]) -> Result<()> {
    let command = crate::stage2::command_line();
    crate::stage2::write_atomic(
        &a.out.join("handoff.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "command": command,
            "rows": rows,
        }))?
        .as_bytes(),
    )?;
    let md = format!(
        "# Handoff benchmark\n\nCommand: `{command}`\n\n{} perturbed and nominal rollouts per \
         method on {}, episodes {}.., seed {}.\n\n{}\nTask success and operator time of the \
         same rollouts (the monitor and the expert operator deciding together):\n\n{}",
        a.rollouts,
        a.task,
        a.first_episode,
        a.seed,
        markdown(rows),
        success_markdown(rows)
    );
    let head = policy_adapters::package::PackageConfig::read(&a.policy)
        .map(|p| p.head)
        .with_context(|| format!("reading the policy package {}", a.policy.display()))?;
    crate::stage2::write_atomic(&a.out.join("handoff.md"), md.as_bytes())?;
    let report = runtime::report::Report {
        title: format!("Handoff benchmark: {}", a.task),
        command,
        seeds: vec![a.seed],
        // The deployed policy is the initial one (round R0); one plot group per condition.
        success: rows
            .iter()
            .flat_map(|r| {
                r.success.iter().map(|c| runtime::report::SuccessRow {
                    method: r.method.clone(),
                    round: "R0".into(),
                    head: head.clone(),
                    task: a.task.clone(),
                    condition: if c.condition == "nominal" {
                        runtime::report::Condition::Nominal
                    } else {
                        runtime::report::Condition::Perturbed
                    },
                    success: c.success,
                    operator_time_fraction: c.operator_fraction,
                    operator_time_s: c.operator_s,
                    control_data_s: None,
                    by_perturbation: Default::default(),
                })
            })
            .collect(),
        handoff: Some(
            rows.iter()
                .map(|r| runtime::report::HandoffRow {
                    method: r.method.clone(),
                    cut_in_recall: r.metrics.cut_in_recall,
                    cut_in_precision: r.metrics.cut_in_precision,
                    cut_out_recall: r.metrics.cut_out_recall,
                    cut_out_precision: r.metrics.cut_out_precision,
                    false_trigger_rate: r.metrics.false_trigger_rate,
                })
                .collect(),
        ),
        rollouts: runtime::report::choose_rollout(&[a.out.join("autointervene-perturbed")])
            .ok()
            .flatten()
            .map(|path| runtime::report::RolloutRef { path, label: None })
            .into_iter()
            .collect(),
        ..Default::default()
    };
    runtime::report::write_html(&report, &a.out.join("report.html"))
        .context("writing the report")?;
    Ok(())
}
