//! Rollouts of a deployed policy on the simulated rig, and the evaluation over a range of
//! episodes that `sim eval` (and every stage of `sim demo` and `sim handoff` that evaluates)
//! runs: resumable by episode from its folder, on parallel workers, optionally stopped at the
//! shortest prefix of episodes that holds K successes with an intervention (`--until`).
//!
//! What a worker deploys (the policy, the monitor, the operator's mode) is opened by the
//! caller: [`evaluate`] asks its `prepare` for one [`Worker`] per parallel worker, with the
//! inference threads that worker may use.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _, Result};
use robot::operator::Outcome;
use runtime::config::DeployConfig;
use runtime::episode::{Deployed, Loop, Parts};
use runtime::recording::{McapSink, WriterOptions};
use sim::{ExpertMode, SimConfig};

use crate::{
    read_results, summarize, until_prefix, write_results, EvalIdentity, EvalSummary, RolloutResult,
    ROLLOUT_PREFIX,
};

/// What one worker deploys: the loop's configuration, the policy under its monitor, and the
/// scripted expert's mode (`None`: nobody takes over).
pub struct Worker {
    /// The loop's configuration.
    pub cfg: DeployConfig,
    /// The policy, its monitor and the memory it is scored against.
    pub deployed: Deployed,
    /// The operator: the scripted expert in this mode, or none.
    pub mode: Option<ExpertMode>,
}

/// Whether [`run_rollouts`] goes on after an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// Run the next episode.
    Continue,
    /// Stop after this one.
    Stop,
}

/// Runs `episodes` of `scene` with `worker`, recording each into `out` as
/// `rollout-<episode>.mcap`; `done` is called after each with its result (`monitor` is the
/// name its result carries). Every episode gets a freshly built rig (physics, simulated
/// firmware, host rig, clock from zero) and expert: the reset between episodes drives the arms
/// home only to within its tolerance, so on a reused rig an episode started from where the
/// previous one left the arms, and its result depended on which episodes ran before it (in a
/// resumed or parallel evaluation, not the same).
pub fn run_rollouts(
    scene: &SimConfig,
    monitor: &str,
    worker: Worker,
    out: &Path,
    episodes: impl IntoIterator<Item = u64>,
    mut done: impl FnMut(&RolloutResult) -> Result<Flow>,
) -> Result<()> {
    let sink = McapSink::new(out, ROLLOUT_PREFIX, WriterOptions::default())?;
    let mut silent = robot::operator::SilentOperator;
    let mut lp = Loop::new(worker.cfg, Some(worker.deployed), Box::new(sink), true);
    for episode in episodes {
        let t = std::time::Instant::now();
        let (mut env, mut rig) = sim::build(scene).context("building the simulated rig")?;
        let mut expert = worker.mode.map(|m| env.expert(m));
        let operator: &mut dyn robot::operator::OperatorInput = match expert.as_mut() {
            Some(e) => e,
            None => &mut silent,
        };
        let mut parts = Parts {
            env: &mut env,
            rig: &mut rig,
            operator,
        };
        let s = lp.run_episode(&mut parts, episode)?;
        let st = &s.end.stats;
        let r = RolloutResult {
            recording: out
                .join(format!("{ROLLOUT_PREFIX}-{episode:06}.mcap"))
                .display()
                .to_string(),
            task: scene.task.name().to_string(),
            episode,
            plan: scene.perturbation.name().to_string(),
            perturbation: env.perturbation().map(|p| p.name().to_string()),
            monitor: monitor.to_string(),
            outcome: s.end.outcome,
            judged_by: s.end.judged_by.clone(),
            steps: s.end.steps,
            operator_steps: st.operator_steps,
            cut_ins: st.cut_ins,
            cut_outs: st.cut_outs,
            faults: st.faults,
            wall_s: t.elapsed().as_secs_f64(),
        };
        if done(&r)? == Flow::Stop {
            break;
        }
    }
    lp.finish()?;
    Ok(())
}

/// One evaluation: episodes `identity.first_episode ..` of `scene`, recorded into `out`.
pub struct Evaluation {
    /// The simulated scene (task, seed, perturbation plan, camera size).
    pub scene: SimConfig,
    /// What the summary names (task, plan and monitor must be those of `scene` and the
    /// workers; a folder holding another evaluation's episodes is refused).
    pub identity: EvalIdentity,
    /// The folder: `episodes.jsonl`, `summary.json` and the recordings.
    pub out: PathBuf,
    /// How many episodes.
    pub episodes: u64,
    /// Stop at the shortest prefix of the episodes holding this many successes with an
    /// intervention (the episodes a parallel worker ran past it are dropped).
    pub until: Option<u64>,
    /// Parallel workers (at most one per episode left).
    pub jobs: usize,
}

impl Evaluation {
    /// Episodes `first_episode .. first_episode + episodes` of `scene` for `policy` under
    /// `monitor` (the identity named from them), recorded into `out`: all of them
    /// (`until: None`), one at a time (`jobs: 1`).
    pub fn new(
        scene: SimConfig,
        monitor: &str,
        policy: &Path,
        first_episode: u64,
        episodes: u64,
        out: PathBuf,
    ) -> Evaluation {
        Evaluation {
            identity: crate::EvalIdentity {
                task: scene.task.name().to_string(),
                plan: scene.perturbation.name().to_string(),
                monitor: monitor.to_string(),
                policy: policy.display().to_string(),
                seed: scene.seed,
                first_episode,
            },
            scene,
            out,
            episodes,
            until: None,
            jobs: 1,
        }
    }
}

/// Opens the [`Worker`] of one parallel worker, given the inference (and CPU retrieval)
/// threads it may use (`None`: a lone worker, the configuration's own).
pub type Prepare<'a> = dyn Fn(Option<usize>) -> Result<Worker> + Sync + 'a;

/// Runs the evaluation `ev`: the episodes not yet in `ev.out/episodes.jsonl` (each result
/// appended and synced as it arrives, so an interruption loses at most the episodes running),
/// then writes `summary.json` and returns the summary. `progress(result, done, successes)`
/// is called on the calling thread after each episode (in completion order).
pub fn evaluate(
    ev: &Evaluation,
    prepare: &Prepare<'_>,
    progress: &mut dyn FnMut(&RolloutResult, usize, usize),
) -> Result<EvalSummary> {
    if ev.episodes == 0 {
        bail!("an evaluation needs at least 1 episode");
    }
    let id = &ev.identity;
    std::fs::create_dir_all(&ev.out).with_context(|| format!("creating {}", ev.out.display()))?;
    let list = ev.out.join("episodes.jsonl");
    let mut results = read_results(&list)?;
    let first = id.first_episode;
    let wanted: Vec<u64> = (first..first + ev.episodes).collect();
    for r in &results {
        if r.task != id.task || r.plan != id.plan || r.monitor != id.monitor {
            bail!(
                "{} holds episodes of another evaluation ({} / {} / {}); use another --out",
                list.display(),
                r.task,
                r.plan,
                r.monitor
            );
        }
    }
    results.retain(|r| wanted.contains(&r.episode));
    // Rewrite the list with only the complete, wanted lines (an interrupted run may have left
    // half a line).
    write_results(&list, &results)?;
    let todo: Vec<u64> = wanted
        .iter()
        .copied()
        .filter(|e| !results.iter().any(|r| r.episode == *e))
        .collect();
    // With `until` K, the episodes that count are the shortest prefix of `wanted`, every one
    // of them run, that holds K successes with an intervention: what a run of one episode at a
    // time would keep, whatever order parallel workers finish in.
    let last_counted = |rs: &[RolloutResult]| until_prefix(&wanted, rs, ev.until?);
    let enough = |rs: &[RolloutResult]| last_counted(rs).is_some();
    if !todo.is_empty() && !enough(&results) {
        if !results.is_empty() {
            tracing::info!(
                "resuming: {} of {} episodes already in {}",
                results.len(),
                wanted.len(),
                list.display()
            );
        }
        let mut file = std::fs::OpenOptions::new()
            .append(true)
            .open(&list)
            .with_context(|| format!("opening {}", list.display()))?;
        let mut record = |r: &RolloutResult| -> Result<Flow> {
            writeln!(file, "{}", serde_json::to_string(r)?)?;
            file.sync_data()?;
            results.push(r.clone());
            let ok = results
                .iter()
                .filter(|r| r.outcome == Outcome::Success)
                .count();
            progress(r, results.len(), ok);
            tracing::info!(
                "episode {}: {:?} ({}), {} steps, {} under the operator; {} of {} done, {ok} \
                 succeeded",
                r.episode,
                r.outcome,
                r.judged_by,
                r.steps,
                r.operator_steps,
                results.len(),
                wanted.len()
            );
            Ok(if enough(&results) {
                Flow::Stop
            } else {
                Flow::Continue
            })
        };
        let jobs = ev.jobs.clamp(1, todo.len());
        if jobs == 1 {
            run_rollouts(
                &ev.scene,
                &id.monitor,
                prepare(None)?,
                &ev.out,
                todo,
                &mut record,
            )?;
        } else {
            run_parallel(ev, prepare, &todo, jobs, &mut record)?;
        }
    }
    if let Some(last) = last_counted(&results) {
        // Parallel workers may have run episodes past the K-th success; a run of one at a
        // time would not have, so they are dropped with their recordings (the segments are
        // cut from every recording in the folder).
        let beyond: Vec<RolloutResult> = results
            .iter()
            .filter(|r| r.episode > last)
            .cloned()
            .collect();
        if !beyond.is_empty() {
            results.retain(|r| r.episode <= last);
            write_results(&list, &results)?;
            for r in &beyond {
                match std::fs::remove_file(&r.recording) {
                    Ok(()) => {}
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(e) => {
                        return Err(e).with_context(|| format!("removing {}", r.recording));
                    }
                }
            }
            tracing::info!(
                "--until {}: reached at episode {last}; dropped {} later episodes a parallel \
                 worker had run",
                ev.until.unwrap_or(0),
                beyond.len()
            );
        }
    }
    results.sort_by_key(|r| r.episode);
    let summary = summarize(id, &results);
    let path = ev.out.join("summary.json");
    fileio::write_atomic(&path, serde_json::to_string_pretty(&summary)?.as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(summary)
}

/// Runs `todo` on `jobs` workers (each takes the next episode nobody has started), each with
/// its own simulator, policy and monitor and `cores / jobs` inference and retrieval threads;
/// `record` sees every result on the calling thread, in completion order. A failing worker
/// stops the others after their current episode, and its error is returned.
fn run_parallel(
    ev: &Evaluation,
    prepare: &Prepare<'_>,
    todo: &[u64],
    jobs: usize,
    record: &mut dyn FnMut(&RolloutResult) -> Result<Flow>,
) -> Result<()> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = (cores / jobs).max(1);
    tracing::info!("{jobs} workers, {threads} inference and retrieval threads each");
    let (tx, rx) = std::sync::mpsc::channel::<RolloutResult>();
    let stop = AtomicBool::new(false);
    let next = AtomicUsize::new(0);
    std::thread::scope(|scope| {
        let workers: Vec<_> = (0..jobs)
            .map(|j| {
                let (tx, stop, next) = (tx.clone(), &stop, &next);
                // The next episode nobody has started, until `stop`.
                let mine = std::iter::from_fn(move || {
                    if stop.load(Ordering::Relaxed) {
                        return None;
                    }
                    todo.get(next.fetch_add(1, Ordering::Relaxed)).copied()
                });
                std::thread::Builder::new()
                    .name(format!("rollouts-{j}"))
                    .spawn_scoped(scope, move || -> Result<()> {
                        let run = || -> Result<()> {
                            run_rollouts(
                                &ev.scene,
                                &ev.identity.monitor,
                                prepare(Some(threads))?,
                                &ev.out,
                                mine,
                                |r| {
                                    let gone = tx.send(r.clone()).is_err();
                                    Ok(if gone || stop.load(Ordering::Relaxed) {
                                        Flow::Stop
                                    } else {
                                        Flow::Continue
                                    })
                                },
                            )
                        };
                        let r = run();
                        if r.is_err() {
                            stop.store(true, Ordering::Relaxed);
                        }
                        r
                    })
            })
            .collect::<std::io::Result<_>>()?;
        drop(tx);
        let mut error = None;
        for r in rx {
            if error.is_some() {
                continue;
            }
            match record(&r) {
                Ok(Flow::Continue) => {}
                Ok(Flow::Stop) => stop.store(true, Ordering::Relaxed),
                Err(e) => {
                    stop.store(true, Ordering::Relaxed);
                    error = Some(e);
                }
            }
        }
        for (j, w) in workers.into_iter().enumerate() {
            let r = w
                .join()
                .unwrap_or_else(|_| Err(anyhow::anyhow!("rollout worker {j} panicked")));
            if let Err(e) = r {
                error.get_or_insert(e.context(format!("rollout worker {j}")));
            }
        }
        error.map_or(Ok(()), Err)
    })
}
