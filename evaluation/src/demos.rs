//! Expert demonstrations on the simulated rig, recorded by the intervention loop (operator
//! authority throughout, the scripted expert in Demo mode, no policy): `sim demos` and the
//! first stage of `sim demo`.

use std::path::Path;

use anyhow::{Context as _, Result};
use robot::operator::Outcome;
use runtime::config::DeployConfig;
use runtime::episode::{Loop, Parts};
use runtime::recording::{McapSink, WriterOptions};
use sim::{ExpertMode, SimConfig};

use crate::DEMO_PREFIX;

/// One set of demonstrations (`train` or `calibration`).
#[derive(Debug, Clone, Copy)]
pub struct DemoSet<'a> {
    /// Its name, in the log.
    pub name: &'a str,
    /// The folder of its recordings (`demo-<episode>.mcap`).
    pub dir: &'a Path,
    /// Successful demonstrations to keep.
    pub wanted: u64,
    /// The first episode index.
    pub first: u64,
    /// Episodes to try at most.
    pub attempts: u64,
}

/// Records the demonstrations of `set` into `set.dir` on `jobs` workers: episodes
/// `set.first`, `set.first + 1`, ... (at most `set.attempts` of them) until `set.wanted` have
/// succeeded. The kept set is
/// the first `wanted` successes in episode order, the one a single worker keeps: workers take
/// the next episode nobody has started while fewer than `wanted` have succeeded, and successes
/// past the `wanted`-th (finished by a worker that had started before the count was reached)
/// are deleted with the failures. `progress(kept)` is called (from the workers) after each
/// success, with the successes so far (at most `set.wanted`). Returns (kept, episodes counted
/// in that order).
pub fn record(
    scene: &SimConfig,
    cfg: &DeployConfig,
    set: &DemoSet<'_>,
    jobs: usize,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<(u64, u64)> {
    let DemoSet {
        name: set,
        dir,
        wanted,
        first,
        attempts,
    } = *set;
    let jobs = jobs.max(1);
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    use std::sync::Mutex;
    let next = AtomicU64::new(0);
    let stop = AtomicBool::new(false);
    // (episode offset, success) of every finished episode.
    let done: Mutex<Vec<(u64, bool)>> = Mutex::new(Vec::new());
    let successes = AtomicU64::new(0);
    let worker = || -> Result<()> {
        let sink = McapSink::new(dir, DEMO_PREFIX, WriterOptions::default())?;
        let mut lp = Loop::new(cfg.clone(), None, Box::new(sink), true);
        let r = (|| -> Result<()> {
            loop {
                if stop.load(Ordering::SeqCst) || successes.load(Ordering::SeqCst) >= wanted {
                    return Ok(());
                }
                let k = next.fetch_add(1, Ordering::SeqCst);
                if k >= attempts {
                    return Ok(());
                }
                let index = first + k;
                // A fresh rig per episode (see `run_rollouts`).
                let (mut env, mut rig) = sim::build(scene).context("building the simulated rig")?;
                let mut expert = env.expert(ExpertMode::Demo);
                let mut parts = Parts {
                    env: &mut env,
                    rig: &mut rig,
                    operator: &mut expert,
                };
                let s = lp.run_episode(&mut parts, index)?;
                let ok = s.end.outcome == Outcome::Success;
                if ok {
                    let n = successes.fetch_add(1, Ordering::SeqCst) + 1;
                    progress(n.min(wanted));
                    tracing::info!(
                        "{set}: episode {index} succeeded ({} steps; {n} so far)",
                        s.end.steps
                    );
                } else {
                    tracing::warn!(
                        "{set}: episode {index} ended {:?} ({}); not kept",
                        s.end.outcome,
                        s.end.judged_by
                    );
                }
                done.lock().expect("not poisoned").push((k, ok));
            }
        })();
        if r.is_err() {
            stop.store(true, Ordering::SeqCst);
        }
        let f = lp.finish().map_err(anyhow::Error::from);
        r.and(f)
    };
    let results: Vec<Result<()>> = if jobs == 1 {
        vec![worker()]
    } else {
        std::thread::scope(|scope| {
            let handles: Vec<_> = (0..jobs)
                .map(|j| {
                    std::thread::Builder::new()
                        .name(format!("demos-{j}"))
                        .spawn_scoped(scope, worker)
                })
                .collect::<std::io::Result<_>>()?;
            Ok::<_, anyhow::Error>(
                handles
                    .into_iter()
                    .enumerate()
                    .map(|(j, h)| {
                        h.join().unwrap_or_else(|_| {
                            Err(anyhow::anyhow!("demonstration worker {j} panicked"))
                        })
                    })
                    .collect(),
            )
        })?
    };
    for r in results {
        r?;
    }
    let mut done = done.into_inner().expect("not poisoned");
    done.sort_unstable();
    let (mut kept, mut tried) = (0, 0);
    for (k, ok) in done {
        let path = dir.join(format!("{DEMO_PREFIX}-{:06}.mcap", first + k));
        if ok && kept < wanted {
            kept += 1;
            tried = k + 1;
            tracing::info!("{set} {kept}/{wanted}: {}", path.display());
        } else {
            if kept < wanted {
                tried = k + 1;
            }
            std::fs::remove_file(&path)
                .with_context(|| format!("removing the unkept demonstration {}", path.display()))?;
        }
    }
    Ok((kept, tried))
}
