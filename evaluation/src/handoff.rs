//! `sim handoff`: the paper's controlled handoff protocol (its Q4 section) on the simulated
//! rig. Every method deploys the same policy package on the same episodes: N rollouts under
//! the perturbation (default: Lidded Box Packing, the 5 cm box shift while the lid is being
//! opened) and N nominal ones, each ending at completion, the time limit (60 s) or the fifth
//! handoff cycle; the scripted expert is the operator. The metrics come from each recording's
//! authority changes and the world's ground truth (`runtime::handoff`). With
//! `window_ablation`, AutoIntervene with and without window updates under the lowered object
//! as well. Each method and condition is an evaluation ([`crate::rollouts::evaluate`]) into
//! DIR/METHOD-CONDITION, resumed by episode; a new method is one more [`Method`] in [`run`].

use anyhow::{bail, Context as _, Result};
use runtime::handoff::{self, HandoffMetrics, RolloutHandoff};
use runtime::recording::{expand_paths, Recording};
use serde::{Deserialize, Serialize};
use sim::{PerturbationKind, PerturbationPlan, SimConfig, TaskKind};
use std::path::{Path, PathBuf};

use crate::open::{MonitorKind, WorkerSpec};
use crate::rollouts::Evaluation;
use crate::stages::write_atomic;

/// What `sim handoff` runs (the command line's options).
#[derive(Debug, Clone)]
pub struct HandoffOptions {
    /// Task.
    pub task: TaskKind,
    /// The perturbation of the perturbed rollouts.
    pub perturbation: PerturbationKind,
    /// Rollouts per method and condition.
    pub rollouts: u64,
    /// Base seed (the same episodes for every method).
    pub seed: u64,
    /// First episode index.
    pub first_episode: u64,
    /// Camera width.
    pub width: usize,
    /// Camera height.
    pub height: usize,
    /// The policy package.
    pub policy: PathBuf,
    /// Its memory.
    pub memory: PathBuf,
    /// Its thresholds.
    pub thresholds: PathBuf,
    /// Deployment config; the protocol sets time_limit_s = 60, max_handoff_cycles = 5 and
    /// capture = "on_demand" unless the file sets them.
    pub config: PathBuf,
    /// A fitted LazyDAgger; without it LazyDAgger is left out.
    pub lazydagger: Option<PathBuf>,
    /// A fitted RND-DAgger, run with W_rec = 5 and 30; without it RND-DAgger is left out.
    pub rnd: Option<PathBuf>,
    /// Leave out the "Human" observer.
    pub no_human: bool,
    /// Also AutoIntervene with and without window updates under the lowered object.
    pub window_ablation: bool,
    /// The output folder (resumable).
    pub out: PathBuf,
    /// Rollouts run at once (`None`: one per core).
    pub jobs: Option<usize>,
    /// The command line, for the results and the report.
    pub command: String,
}

/// One method of the table: its name, its folder's prefix, and who switches.
#[derive(Debug, Clone)]
pub struct Method {
    /// Its name in the table.
    pub name: String,
    /// Its folders' prefix.
    pub slug: String,
    /// Who decides the handoffs.
    pub monitor: MonitorKind,
    /// AutoIntervene's ablation (`full`: none).
    pub ablation: &'static str,
    /// LazyDAgger / RND-DAgger: the fitted file.
    pub baseline: Option<PathBuf>,
    /// RND-DAgger: W_rec.
    pub dwell: Option<usize>,
}

impl Method {
    fn new(name: &str, slug: &str, monitor: MonitorKind) -> Method {
        Method {
            name: name.into(),
            slug: slug.into(),
            monitor,
            ablation: "full",
            baseline: None,
            dwell: None,
        }
    }

    fn ablation(mut self, ablation: &'static str) -> Method {
        self.ablation = ablation;
        self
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
    let sum = crate::EvalSummary::load(&dir.join("summary.json"))?;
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

/// Runs `sim handoff`: every method on the same episodes into `a.out`; returns the rows.
pub fn run(a: &HandoffOptions) -> Result<Vec<HandoffResult>> {
    if a.rollouts == 0 {
        bail!("--rollouts must be at least 1");
    }
    let perturbations = a.task.perturbations();
    if !perturbations.contains(&a.perturbation)
        || (a.window_ablation && !perturbations.contains(&PerturbationKind::LoweredObject))
    {
        bail!(
            "task {} has no perturbation {}",
            a.task.name(),
            if perturbations.contains(&a.perturbation) {
                PerturbationKind::LoweredObject.name()
            } else {
                a.perturbation.name()
            }
        );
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
    write_atomic(&cfg, toml::to_string(&table)?.as_bytes())?;

    let mut methods = vec![
        Method::new("AutoIntervene", "autointervene", MonitorKind::Autointervene),
        Method::new(
            "w/o visual support",
            "no-visual-support",
            MonitorKind::Autointervene,
        )
        .ablation("no_visual_support"),
        Method::new(
            "w/o action risk",
            "no-action-risk",
            MonitorKind::Autointervene,
        )
        .ablation("no_action_risk"),
    ];
    if let Some(f) = &a.lazydagger {
        let mut m = Method::new("LazyDAgger", "lazydagger", MonitorKind::Lazydagger);
        m.baseline = Some(f.clone());
        methods.push(m);
    }
    if let Some(f) = &a.rnd {
        for w in [5, 30] {
            let mut m = Method::new(
                &format!("RND-DAgger (W_rec = {w})"),
                &format!("rnd-w{w}"),
                MonitorKind::Rnd,
            );
            m.baseline = Some(f.clone());
            m.dwell = Some(w);
            methods.push(m);
        }
    }
    if !a.no_human {
        methods.push(Method::new("Human", "human", MonitorKind::Human));
    }
    let mut runs: Vec<(Method, PerturbationKind)> =
        methods.into_iter().map(|m| (m, a.perturbation)).collect();
    if a.window_ablation {
        runs.push((
            Method::new(
                "AutoIntervene (lowered object)",
                "autointervene-lowered",
                MonitorKind::Autointervene,
            ),
            PerturbationKind::LoweredObject,
        ));
        runs.push((
            Method::new(
                "w/o window updates (lowered object)",
                "no-window-updates-lowered",
                MonitorKind::Autointervene,
            )
            .ablation("no_window_updates"),
            PerturbationKind::LoweredObject,
        ));
    }

    let jobs = a
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let mut rows = Vec::new();
    for (m, perturbation) in &runs {
        let mut dirs = Vec::new();
        // The window-update ablation is measured on perturbed rollouts only (its recall).
        let conditions: &[PerturbationPlan] = if m.slug.ends_with("-lowered") {
            &[PerturbationPlan::Always(*perturbation)]
        } else {
            &[
                PerturbationPlan::Always(*perturbation),
                PerturbationPlan::None,
            ]
        };
        for &cond in conditions {
            let dir = a.out.join(format!(
                "{}-{}",
                m.slug,
                if cond == PerturbationPlan::None {
                    "nominal"
                } else {
                    "perturbed"
                }
            ));
            let mut scene = SimConfig::new(a.task);
            scene.seed = a.seed;
            scene.perturbation = cond;
            scene.width = a.width;
            scene.height = a.height;
            let mut spec = WorkerSpec::new(
                a.policy.clone(),
                a.memory.clone(),
                a.thresholds.clone(),
                cfg.clone(),
                m.monitor,
            );
            spec.ablation = m.ablation.into();
            spec.baseline = m.baseline.clone();
            spec.dwell = m.dwell;
            let ev = Evaluation {
                jobs,
                ..Evaluation::new(
                    scene,
                    m.monitor.name(),
                    &a.policy,
                    a.first_episode,
                    a.rollouts,
                    dir.clone(),
                )
            };
            if !dir.join("summary.json").exists() {
                tracing::info!(
                    "[{} {}] {} episodes from {} into {}",
                    m.name,
                    cond.name(),
                    a.rollouts,
                    a.first_episode,
                    dir.display()
                );
                crate::progress::evaluate_shown(&ev, &spec)
                    .with_context(|| format!("{} {}", m.name, cond.name()))?;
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
            perturbation: perturbation.name().into(),
            metrics: handoff::aggregate(&p, &n),
            rollouts: perturbed,
            success,
        });
        write(a, &rows)?;
    }
    Ok(rows)
}

fn write(a: &HandoffOptions, rows: &[HandoffResult]) -> Result<()> {
    let command = a.command.clone();
    write_atomic(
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
        a.task.name(),
        a.first_episode,
        a.seed,
        markdown(rows),
        success_markdown(rows)
    );
    let head = policy_adapters::package::PackageConfig::read(&a.policy)
        .map(|p| p.head)
        .with_context(|| format!("reading the policy package {}", a.policy.display()))?;
    write_atomic(&a.out.join("handoff.md"), md.as_bytes())?;
    let report = crate::report::Report {
        title: format!("Handoff benchmark: {}", a.task.name()),
        command,
        seeds: vec![a.seed],
        // The deployed policy is the initial one (round R0); one plot group per condition.
        success: rows
            .iter()
            .flat_map(|r| {
                r.success.iter().map(|c| crate::report::SuccessRow {
                    method: r.method.clone(),
                    round: "R0".into(),
                    head: head.clone(),
                    task: a.task.name().into(),
                    condition: if c.condition == "nominal" {
                        crate::report::Condition::Nominal
                    } else {
                        crate::report::Condition::Perturbed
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
                .map(|r| crate::report::HandoffRow {
                    method: r.method.clone(),
                    cut_in_recall: r.metrics.cut_in_recall,
                    cut_in_precision: r.metrics.cut_in_precision,
                    cut_out_recall: r.metrics.cut_out_recall,
                    cut_out_precision: r.metrics.cut_out_precision,
                    false_trigger_rate: r.metrics.false_trigger_rate,
                })
                .collect(),
        ),
        rollouts: crate::report::choose_rollout(&[a.out.join("autointervene-perturbed")])
            .ok()
            .flatten()
            .map(|path| crate::report::RolloutRef { path, label: None })
            .into_iter()
            .collect(),
        ..Default::default()
    };
    crate::report::write_html(&report, &a.out.join("report.html")).context("writing the report")?;
    Ok(())
}
