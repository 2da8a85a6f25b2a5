//! `autointervene.evaluate`: an evaluation of a policy package on the simulated rig, the same
//! `evaluation::rollouts::evaluate` that `autointervene sim eval` runs (cargo feature `sim`,
//! which links MuJoCo: the wheel then needs the `mujoco` wheel's library beside it).

use std::path::PathBuf;

use evaluation::open::{open_worker, MonitorKind, WorkerSpec};
use evaluation::rollouts::Evaluation;
use pyo3::prelude::*;
use sim::{PerturbationPlan, SimConfig, TaskKind};

use crate::{bad_arg, AutoInterveneError};

/// Runs episodes `first_episode .. first_episode + episodes` of `task` (seed `seed`, the
/// perturbation plan `perturbation`, cameras `width x height`) for the policy package under
/// `monitor` (`none`, `autointervene`, `human`; `lazydagger` and `rnd` take a fitted
/// `baseline` file), each recorded into `out` with `episodes.jsonl` and `summary.json`, as
/// `autointervene sim eval` does; resumable in the same folder. Returns the summary (a dict:
/// success with its 95% Wilson interval, per perturbation, operator time).
#[pyfunction]
#[pyo3(signature = (
    task, policy, memory, thresholds, config, out, *, episodes = 25,
    first_episode = evaluation::EVAL_EPISODES, seed = 0, perturbation = "none",
    monitor = "autointervene", baseline = None, width = 320, height = 240, jobs = 1
))]
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    py: Python<'_>,
    task: &str,
    policy: PathBuf,
    memory: PathBuf,
    thresholds: PathBuf,
    config: PathBuf,
    out: PathBuf,
    episodes: u64,
    first_episode: u64,
    seed: u64,
    perturbation: &str,
    monitor: &str,
    baseline: Option<PathBuf>,
    width: usize,
    height: usize,
    jobs: usize,
) -> PyResult<Py<PyAny>> {
    let task: TaskKind = task.parse().map_err(|e| bad_arg("task", e))?;
    let plan: PerturbationPlan = perturbation
        .parse()
        .map_err(|e| bad_arg("perturbation", e))?;
    let monitor: MonitorKind = monitor.parse().map_err(|e| bad_arg("monitor", e))?;
    if episodes == 0 {
        return Err(bad_arg("episodes", "must be at least 1"));
    }
    if jobs == 0 {
        return Err(bad_arg("jobs", "must be at least 1"));
    }
    let mut scene = SimConfig::new(task);
    scene.seed = seed;
    scene.perturbation = plan;
    scene.width = width;
    scene.height = height;
    scene.check().map_err(|e| bad_arg("perturbation", e))?;
    let mut spec = WorkerSpec::new(policy, memory, thresholds, config, monitor);
    spec.baseline = baseline;
    let ev = Evaluation {
        jobs,
        ..Evaluation::new(
            scene,
            monitor.name(),
            &spec.policy,
            first_episode,
            episodes,
            out,
        )
    };
    let summary = py
        .detach(|| {
            evaluation::rollouts::evaluate(
                &ev,
                &|threads| open_worker(&spec, threads),
                &mut |_, _, _| {},
            )
            .and_then(|s| Ok(serde_json::to_string(&s)?))
        })
        .map_err(|e| AutoInterveneError::new_err(format!("{e:#}")))?;
    py.import("json")?
        .call_method1("loads", (summary,))
        .map(|v| v.unbind())
}
