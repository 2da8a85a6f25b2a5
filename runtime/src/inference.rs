//! Inference off the control thread: one worker thread owns the policy adapter and the handoff
//! monitor, so that the monitor always scores a proposal against the very observation it was
//! computed from, and a slow proposal never stalls the command stream.
//!
//! The control thread sends [`Job`]s in order (a proposal request, an adapter reset, a forced
//! authority) and reads [`Done`] results without blocking. At most one proposal is in flight:
//! a single adapter cannot run two proposals at once, and a request made while it is busy would
//! be computed from an observation that is already old when its turn comes.

use crate::record::{EvaluationRecord, ProposalRecord};
use engine::monitor::{HandoffMonitor, Mode, Thresholds};
use engine::query::Query;
use policy_adapters::{Observation, Pixels, PolicyAdapter};
use robot::camera::Frame;
use std::sync::mpsc::{self, Receiver, Sender, TryRecvError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Joint-and-gripper command size of the bimanual rig.
pub const ACTION_DIM: usize = 14;

/// A proposal request: the observation of one step.
#[derive(Debug, Clone)]
pub struct Request {
    /// Run-unique id.
    pub id: u64,
    /// Authority epoch at the time of the request (see [`crate::episode`]).
    pub epoch: u64,
    /// The step whose observation this is.
    pub step: u64,
    /// Rig time of the observation.
    pub observed: Duration,
    /// One frame per camera (all the same size).
    pub frames: Arc<Vec<Frame>>,
    /// The 28-dim state.
    pub state: [f32; 28],
    /// Evaluate it with the monitor.
    pub evaluate: bool,
    /// Made under operator authority.
    pub background: bool,
}

/// What the worker is asked to do, in order.
#[derive(Debug)]
pub enum Job {
    /// Propose (and perhaps evaluate).
    Propose(Box<Request>),
    /// `PolicyAdapter::reset` (every return of control to the policy).
    ResetAdapter,
    /// `HandoffMonitor::force_authority`.
    Force(Mode),
    /// A new episode: `HandoffMonitor::reset(start)` and `PolicyAdapter::reset`.
    NewEpisode(Mode, u64),
    /// `HandoffMonitor::observe_operator_action`: the action executed at `step` under
    /// operator authority, sent when the step is recorded. The evaluation at a step decides who
    /// executes it and so comes before its action: the evaluation of `step + 1` is the first to
    /// see it (LazyDAgger's cut-out compares the background proposal with it).
    OperatorAction {
        /// The step.
        step: u64,
        /// The executed action (the leaders' positions), robot units.
        action: [f32; ACTION_DIM],
    },
}

/// A successful proposal.
#[derive(Debug, Clone)]
pub struct Output {
    /// The proposal as recorded (`ready` is filled in by the control thread).
    pub proposal: Box<ProposalRecord>,
    /// The chunk as rig commands.
    pub chunk: Vec<[f32; ACTION_DIM]>,
    /// The evaluation, when asked for (`time` and `applied` are the control thread's).
    pub evaluation: Option<Box<EvaluationRecord>>,
}

/// A failure of the worker: which part and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WorkerFault {
    /// `policy` or `monitor`.
    pub source: &'static str,
    /// Short kind (`adapter_error`, `non_finite`, `shape`, `monitor_error`, `panic`).
    pub kind: &'static str,
    /// The message.
    pub message: String,
}

/// The answer to one request.
#[derive(Debug, Clone)]
pub struct Done {
    /// The request's id.
    pub id: u64,
    /// The request's epoch.
    pub epoch: u64,
    /// The request's step.
    pub step: u64,
    /// The request's observation time.
    pub observed: Duration,
    /// Whether it was a background proposal.
    pub background: bool,
    /// Wall time the worker spent.
    pub latency: Duration,
    /// The result.
    pub result: Result<Output, WorkerFault>,
}

/// The worker thread and its channels.
pub struct Worker {
    jobs: Option<Sender<Job>>,
    done: Receiver<Done>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Worker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Worker").finish_non_exhaustive()
    }
}

/// Why the worker cannot be reached.
#[derive(Debug, thiserror::Error)]
#[error("the inference worker has stopped")]
pub struct WorkerGone;

impl Worker {
    /// Starts the worker with a policy, a monitor, the memory's trajectory names (for the
    /// references of recorded evaluations) and the thresholds in force (recorded beside each
    /// evaluation).
    pub fn spawn(
        adapter: Box<dyn PolicyAdapter>,
        monitor: Box<dyn HandoffMonitor>,
        names: Vec<String>,
        thresholds: Option<Thresholds>,
        query_shape: (usize, usize, usize),
    ) -> Worker {
        let (jobs_tx, jobs_rx) = mpsc::channel::<Job>();
        let (done_tx, done_rx) = mpsc::channel::<Done>();
        let thread = std::thread::Builder::new()
            .name("inference".into())
            .spawn(move || {
                let mut w = WorkerState {
                    adapter,
                    monitor,
                    names,
                    thresholds,
                    query: None,
                    query_shape,
                    pixels: Vec::new(),
                };
                while let Ok(job) = jobs_rx.recv() {
                    match job {
                        Job::Propose(r) => {
                            let t0 = Instant::now();
                            let result =
                                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                                    w.run(&r)
                                }))
                                .unwrap_or_else(|p| {
                                    Err(WorkerFault {
                                        source: "policy",
                                        kind: "panic",
                                        message: panic_message(&p),
                                    })
                                });
                            let done = Done {
                                id: r.id,
                                epoch: r.epoch,
                                step: r.step,
                                observed: r.observed,
                                background: r.background,
                                latency: t0.elapsed(),
                                result,
                            };
                            if done_tx.send(done).is_err() {
                                break;
                            }
                        }
                        Job::ResetAdapter => w.adapter.reset(),
                        Job::Force(mode) => w.monitor.force_authority(mode),
                        Job::NewEpisode(mode, episode) => {
                            w.monitor.reset(mode);
                            w.adapter.reset();
                            w.adapter.reseed_episode(episode);
                        }
                        Job::OperatorAction { step, action } => {
                            w.monitor.observe_operator_action(step, &action)
                        }
                    }
                }
            })
            .expect("spawning the inference thread");
        Worker {
            jobs: Some(jobs_tx),
            done: done_rx,
            thread: Some(thread),
        }
    }

    /// Queues a job.
    pub fn send(&self, job: Job) -> Result<(), WorkerGone> {
        self.jobs
            .as_ref()
            .ok_or(WorkerGone)?
            .send(job)
            .map_err(|_| WorkerGone)
    }

    /// A finished request, if one is ready (never blocks).
    pub fn try_done(&self) -> Result<Option<Done>, WorkerGone> {
        match self.done.try_recv() {
            Ok(d) => Ok(Some(d)),
            Err(TryRecvError::Empty) => Ok(None),
            Err(TryRecvError::Disconnected) => Err(WorkerGone),
        }
    }

    /// Waits for the next finished request (simulated time only, where the wall time of
    /// inference is not the robot's time).
    pub fn wait_done(&self) -> Result<Done, WorkerGone> {
        self.done.recv().map_err(|_| WorkerGone)
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.jobs.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn panic_message(p: &Box<dyn std::any::Any + Send>) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "panic".to_string()
    }
}

struct WorkerState {
    adapter: Box<dyn PolicyAdapter>,
    monitor: Box<dyn HandoffMonitor>,
    names: Vec<String>,
    thresholds: Option<Thresholds>,
    query: Option<Query>,
    /// `(views, chunk_steps H_r, action_dim)` of the monitor's memory.
    query_shape: (usize, usize, usize),
    pixels: Vec<u8>,
}

fn policy_fault(kind: &'static str, message: String) -> WorkerFault {
    WorkerFault {
        source: "policy",
        kind,
        message,
    }
}

impl WorkerState {
    fn run(&mut self, r: &Request) -> Result<Output, WorkerFault> {
        let (w, h) = frames_to_planar(&r.frames, &mut self.pixels)
            .map_err(|m| policy_fault("observation", m))?;
        let obs = Observation {
            cameras: r.frames.len(),
            height: h,
            width: w,
            pixels: Pixels::U8(&self.pixels),
            state: &r.state,
        };
        let p = self
            .adapter
            .propose(&obs)
            .map_err(|e| policy_fault("adapter_error", e.to_string()))?;
        if p.action_dim() != ACTION_DIM {
            return Err(policy_fault(
                "shape",
                format!(
                    "the policy proposes {}-dim actions; the rig takes {ACTION_DIM}",
                    p.action_dim()
                ),
            ));
        }
        for (what, values) in [("embeddings", p.embeddings()), ("actions", p.actions())] {
            if let Some((i, v)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(policy_fault(
                    "non_finite",
                    format!("proposal {what} hold {v} at flat index {i}"),
                ));
            }
        }
        let chunk: Vec<[f32; ACTION_DIM]> = p
            .actions()
            .chunks_exact(ACTION_DIM)
            .map(|a| a.try_into().expect("exact chunks"))
            .collect();
        let proposal = Box::new(ProposalRecord {
            id: r.id,
            step: r.step,
            observed: r.observed,
            ready: r.observed,
            latency: Duration::ZERO,
            background: r.background,
            views: p.views(),
            dim: p.embedding_dim(),
            embeddings: p.embeddings().to_vec(),
            horizon: p.horizon(),
            action_dim: p.action_dim(),
            actions: p.actions().to_vec(),
        });
        let evaluation = if r.evaluate {
            Some(Box::new(self.evaluate(&proposal, r.step)?))
        } else {
            None
        };
        Ok(Output {
            proposal,
            chunk,
            evaluation,
        })
    }

    fn evaluate(&mut self, p: &ProposalRecord, step: u64) -> Result<EvaluationRecord, WorkerFault> {
        let monitor_fault = |kind: &'static str, message: String| WorkerFault {
            source: "monitor",
            kind,
            message,
        };
        let (views, hr, a) = self.query_shape;
        if p.views != views || p.action_dim != a || p.horizon < hr {
            return Err(monitor_fault(
                "shape",
                format!(
                    "proposal has {} views, {} x {} actions; the memory needs {views} views and at least {hr} x {a}",
                    p.views, p.horizon, p.action_dim
                ),
            ));
        }
        let q = self
            .query
            .get_or_insert_with(|| Query::with_shape(views, p.dim, hr, a));
        q.set(&p.embeddings, &p.actions)
            .map_err(|e| monitor_fault("query", e.to_string()))?;
        let e = self
            .monitor
            .evaluate(q, step)
            .map_err(|e| monitor_fault("monitor_error", e.to_string()))?;
        let th = self.thresholds.map(|t| *t.of(e.mode));
        let names = &self.names;
        Ok(EvaluationRecord {
            proposal: p.id,
            frame: e.step,
            time: Duration::ZERO,
            mode: e.mode,
            visual_support: e.scores.as_ref().map(|s| s.visual_support),
            action_risk: e.scores.as_ref().map(|s| s.action_risk),
            action_risk_smoothed: e.smoothed_risk,
            group: e.scores.as_ref().map(|s| s.group),
            references: e
                .scores
                .as_ref()
                .map(|s| {
                    s.references
                        .iter()
                        .map(|r| {
                            let name = names
                                .get(r.trajectory)
                                .cloned()
                                .unwrap_or_else(|| r.trajectory.to_string());
                            (name, r.u)
                        })
                        .collect()
                })
                .unwrap_or_default(),
            accepted: e.accepted,
            reason: e.reason.as_str().to_string(),
            counter: e.counter,
            authority: e.authority,
            threshold_support: th.map(|t| t.visual_support),
            threshold_risk: th.map(|t| t.action_risk),
            switched: e.switched,
            applied: true,
            late_steps: 0,
        })
    }
}

/// Converts `C` interleaved `H x W x 3` frames into the `[C, 3, H, W]` planar layout the
/// policy adapters take; returns `(width, height)`.
pub fn frames_to_planar(frames: &[Frame], out: &mut Vec<u8>) -> Result<(usize, usize), String> {
    let first = frames.first().ok_or("no camera frames")?;
    let (w, h) = (first.width, first.height);
    out.clear();
    out.reserve(frames.len() * 3 * w * h);
    for (c, f) in frames.iter().enumerate() {
        if (f.width, f.height) != (w, h) {
            return Err(format!(
                "camera {c} delivers {}x{} frames, camera 0 {w}x{h}; the policy needs one size",
                f.width, f.height
            ));
        }
        f.check().map_err(|e| format!("camera {c}: {e}"))?;
        for ch in 0..3 {
            out.extend(f.rgb.iter().skip(ch).step_by(3));
        }
    }
    Ok((w, h))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn planar_layout_matches_the_definition() {
        let mut f = Frame::black(2, 1);
        f.rgb = vec![1, 2, 3, 4, 5, 6];
        let mut g = Frame::black(2, 1);
        g.rgb = vec![10, 20, 30, 40, 50, 60];
        let mut out = Vec::new();
        assert_eq!(frames_to_planar(&[f, g], &mut out).unwrap(), (2, 1));
        assert_eq!(out, vec![1, 4, 2, 5, 3, 6, 10, 40, 20, 50, 30, 60]);
    }

    #[test]
    fn mismatched_frames_are_refused() {
        let mut out = Vec::new();
        let e = frames_to_planar(&[Frame::black(2, 2), Frame::black(3, 2)], &mut out).unwrap_err();
        assert!(e.contains("camera 1"), "{e}");
        let mut bad = Frame::black(2, 2);
        bad.rgb.pop();
        assert!(frames_to_planar(&[bad], &mut out).is_err());
    }
}
