//! Seeded synthetic episodes as the loop would record them (tests of recordings, segments,
//! exports and replay; the schedule is simple, not the SPEC's).
//!
//! Time runs at the rig rate (5 ms cycles); step `s` starts at cycle `ceil(s * 200 / 30)`.
//! Steps inside `operator` intervals are executed by the operator, the others by the policy.
//! Every `proposal_every` steps a proposal is made (background under the operator) and
//! evaluated at once.

use crate::record::*;
use engine::monitor::Mode;
use robot::camera::Frame;
use robot::environment::{EpisodeSetup, WorldEvent};
use robot::operator::{OperatorCommand, Outcome};
use robot::rig::Authority;
use std::ops::Range;
use std::sync::Arc;
use std::time::Duration;

/// What to generate.
#[derive(Debug, Clone)]
pub struct SyntheticEpisode {
    /// Episode index.
    pub episode: u64,
    /// Task label.
    pub task: String,
    /// Camera names.
    pub cameras: Vec<String>,
    /// Frame size.
    pub width: usize,
    /// Frame size.
    pub height: usize,
    /// Policy steps.
    pub steps: u64,
    /// Step intervals executed by the operator (sorted, disjoint).
    pub operator: Vec<Range<u64>>,
    /// How it ends.
    pub outcome: Outcome,
    /// `None`: a demonstration (no policy, no proposals).
    pub policy: Option<Identity>,
    /// Embedding size `D` of proposals.
    pub dim: usize,
    /// Chunk length `H` of proposals.
    pub horizon: usize,
    /// A proposal every this many steps.
    pub proposal_every: u64,
    /// Seed of the values.
    pub seed: u64,
}

impl SyntheticEpisode {
    /// A small rollout: 2 cameras of 32x24, 60 steps, operator on steps 10..25 and 40..60,
    /// success, D = 8, H = 20, a proposal every 5 steps.
    pub fn rollout() -> Self {
        SyntheticEpisode {
            episode: 0,
            task: "fold".into(),
            cameras: vec!["top".into(), "wrist_left".into()],
            width: 32,
            height: 24,
            steps: 60,
            operator: vec![10..25, 40..60],
            outcome: Outcome::Success,
            policy: Some(Identity {
                path: "packages/act".into(),
                hash: "00112233aabbccdd".into(),
            }),
            dim: 8,
            horizon: 20,
            proposal_every: 5,
            seed: 7,
        }
    }

    /// A demonstration: the operator throughout, no policy.
    pub fn demonstration() -> Self {
        let mut d = SyntheticEpisode::rollout();
        d.policy = None;
        d.operator = std::iter::once(0..d.steps).collect();
        d
    }

    fn authority(&self, step: u64) -> Authority {
        if self.operator.iter().any(|r| r.contains(&step)) {
            Authority::Operator
        } else {
            Authority::Policy
        }
    }

    /// The value of a pseudo-random stream at `(a, b)`, in `[-1, 1)`.
    fn value(&self, a: u64, b: u64) -> f32 {
        let mut x = self
            .seed
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(a.wrapping_mul(0xBF58_476D_1CE4_E5B9))
            .wrapping_add(b.wrapping_mul(0x94D0_49BB_1331_11EB));
        x ^= x >> 31;
        x = x.wrapping_mul(0xD6E8_FEB8_6659_FD93);
        x ^= x >> 29;
        ((x >> 40) as f32 / (1u64 << 23) as f32) - 1.0
    }

    /// The frame of camera `c` at step `s`: a gradient whose blue moves with the step, the camera
    /// and the seed.
    pub fn frame(&self, c: usize, s: u64, time: Duration) -> Frame {
        let (w, h) = (self.width, self.height);
        let mut rgb = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let p = (y * w + x) * 3;
                rgb[p] = ((x * 255) / w.max(1)) as u8;
                rgb[p + 1] = ((y * 255) / h.max(1)) as u8;
                rgb[p + 2] = ((s as usize * 8 + c * 60 + self.seed as usize * 37) % 256) as u8;
            }
        }
        Frame {
            time,
            seq: s,
            width: w,
            height: h,
            rgb,
        }
    }

    /// The 14-dim action executed at step `s`.
    pub fn action(&self, s: u64) -> Vec<f32> {
        (0..14).map(|j| self.value(s, j) * 0.5).collect()
    }

    /// The records of the episode, in the order the loop writes them, and its tally.
    pub fn records(&self) -> (Vec<Record>, EpisodeStats) {
        let cycle = Duration::from_millis(5);
        let step_time = |s: u64| cycle * (s * 200).div_ceil(30) as u32;
        let t0 = Duration::from_secs(100);
        let mut out = Vec::new();
        let mut stats = EpisodeStats::default();
        let start_authority = self.authority(0);
        out.push(Record::EpisodeStart(Box::new(EpisodeStart {
            episode: self.episode,
            time: t0,
            setup: EpisodeSetup {
                task: self.task.clone(),
                seed: Some(self.seed),
                detail: serde_json::json!({"scene": "synthetic"}),
            },
            start: start_authority,
            policy: self.policy.clone(),
            memory: self.policy.as_ref().map(|_| Identity {
                path: "memory.aim".into(),
                hash: "ffeeddccbbaa9988".into(),
            }),
            thresholds: None,
            config: "[schedule]\npolicy_action_hz = 30.0\n".into(),
            cameras: self.cameras.clone(),
            action_hz: 30.0,
            rig_hz: 200.0,
            switching: None,
        })));
        out.push(Record::Authority(AuthorityRecord {
            time: t0,
            step: 0,
            to: start_authority,
            cause: "episode_start".into(),
        }));
        let mut next_cycle = 0u64;
        let mut proposal_id = 0u64;
        let mut counter = 0usize;
        for s in 0..self.steps {
            let ts = t0 + step_time(s);
            let auth = self.authority(s);
            if s > 0 && auth != self.authority(s - 1) {
                let cause = if s % 2 == 0 { "monitor" } else { "operator" };
                if cause == "operator" {
                    out.push(Record::Operator(OperatorRecord {
                        time: ts,
                        step: s,
                        command: match auth {
                            Authority::Operator => OperatorCommand::TakeOver,
                            Authority::Policy => OperatorCommand::HandBack,
                        },
                    }));
                }
                out.push(Record::Authority(AuthorityRecord {
                    time: ts,
                    step: s,
                    to: auth,
                    cause: cause.into(),
                }));
                match auth {
                    Authority::Operator => stats.cut_ins += (cause == "monitor") as u64,
                    Authority::Policy => stats.cut_outs += (cause == "monitor") as u64,
                }
            }
            let frames: Vec<Frame> = (0..self.cameras.len())
                .map(|c| self.frame(c, s, ts))
                .collect();
            out.push(Record::Frames(FrameSet {
                step: s,
                frames: Arc::new(frames),
            }));
            let state: Vec<f32> = (0..28).map(|j| self.value(s + 1000, j)).collect();
            let action = self.action(s);
            let leader: Vec<f32> = action.iter().map(|a| a + 0.001).collect();
            let proposes = self.policy.is_some() && s % self.proposal_every == 0;
            if proposes {
                let id = proposal_id;
                proposal_id += 1;
                let views = self.cameras.len();
                out.push(Record::Proposal(Box::new(ProposalRecord {
                    id,
                    step: s,
                    observed: ts,
                    ready: ts + Duration::from_millis(40),
                    latency: Duration::from_millis(40),
                    background: auth == Authority::Operator,
                    views,
                    dim: self.dim,
                    embeddings: (0..views * self.dim)
                        .map(|j| self.value(s + 2000, j as u64))
                        .collect(),
                    horizon: self.horizon,
                    action_dim: 14,
                    actions: (0..self.horizon as u64)
                        .flat_map(|h| self.action(s + h))
                        .collect(),
                })));
                stats.proposals += 1;
                let mode = match auth {
                    Authority::Policy => Mode::Policy,
                    Authority::Operator => Mode::Operator,
                };
                let accepted = self.value(s, 99) > -0.5;
                counter = if accepted { 0 } else { counter + 1 };
                out.push(Record::Evaluation(Box::new(EvaluationRecord {
                    proposal: id,
                    frame: s,
                    time: ts + Duration::from_millis(41),
                    mode,
                    visual_support: Some(0.5 + 0.25 * self.value(s, 1) as f64),
                    action_risk: Some(0.1 + 0.05 * self.value(s, 2) as f64),
                    action_risk_smoothed: Some(0.1 + 0.04 * self.value(s, 3) as f64),
                    group: Some(s as usize % 3),
                    references: vec![("demo_000".into(), s), ("demo_001".into(), s + 1)],
                    accepted,
                    reason: if accepted { "accepted" } else { "rejected" }.into(),
                    counter,
                    authority: mode,
                    threshold_support: Some(0.4),
                    threshold_risk: Some(0.2),
                    switched: false,
                    applied: true,
                    late_steps: 1,
                })));
                stats.evaluations += 1;
            }
            out.push(Record::Step(StepRecord {
                step: s,
                time: ts,
                authority: auth,
                state,
                action: action.clone(),
                leader,
                frame_seq: vec![s; self.cameras.len()],
                proposal: (auth == Authority::Policy && self.policy.is_some())
                    .then(|| proposal_id.saturating_sub(1)),
            }));
            stats.steps += 1;
            stats.operator_steps += (auth == Authority::Operator) as u64;
            // The rig cycles of this step.
            let end = (s + 1) * 200;
            while next_cycle * 30 < end {
                out.push(Record::Command(CommandRecord {
                    time: t0 + cycle * next_cycle as u32,
                    authority: auth,
                    submitted: (auth == Authority::Policy).then(|| action.clone()),
                    targets: action.clone(),
                }));
                stats.cycles += 1;
                next_cycle += 1;
            }
            if s == self.steps / 2 {
                out.push(Record::World(WorldEvent {
                    time: ts,
                    kind: "subtask".into(),
                    detail: serde_json::json!({"name": "grasp", "step": s}),
                }));
            }
            if s == 3 {
                out.push(Record::Fault(FaultRecord {
                    time: ts,
                    step: s,
                    source: "camera".into(),
                    kind: "stale".into(),
                    message: "camera wrist_left: frame 120 ms old".into(),
                }));
                stats.faults += 1;
            }
        }
        out.push(Record::EpisodeEnd(Box::new(EpisodeEnd {
            episode: self.episode,
            time: t0 + cycle * next_cycle as u32,
            steps: self.steps,
            outcome: self.outcome,
            judged_by: "checker".into(),
            stats: stats.clone(),
        })));
        (out, stats)
    }
}
