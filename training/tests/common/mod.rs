//! Shared fixtures: a small recorded data set (synthetic demonstrations and the intervention
//! segments of a synthetic rollout, written as MCAP recordings) and its `adapt plan` manifest.
//!
//! The episodes come from `runtime::recording::synthetic` with learnable contents: the
//! executed actions are smooth functions of the episode phase, the state's positions follow
//! them and each camera shows a bright square whose position moves with the phase, so a chunk
//! is a function of the observation (the synthetic module's own values are independent
//! random numbers per step, which no policy can fit in a few hundred steps).

#![allow(dead_code)]

use runtime::adapt::{plan, Examples, Item, LAMBDA_MIX};
use runtime::record::{Record, RecordSink};
use runtime::recording::synthetic::SyntheticEpisode;
use runtime::recording::{McapSink, Recording, WriterOptions};
use runtime::segments::{extract, ExtractOptions, Extraction};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use training::{HeadKind, TrainOptions};

/// The executed action of step `s` of an episode of `t` steps with phase offset `off`.
pub fn action(s: u64, t: u64, off: f32) -> Vec<f32> {
    let phi = s as f32 / t as f32 + off;
    (0..14)
        .map(|j| 0.4 * (std::f32::consts::TAU * phi + 0.7 * j as f32).sin() + 0.02 * j as f32)
        .collect()
}

/// Writes `ep` with learnable contents (see the module docs); returns the file.
pub fn record(dir: &Path, ep: &SyntheticEpisode, off: f32) -> PathBuf {
    record_with_pause(dir, ep, off, 0..0)
}

/// [`record`], with the operator pausing over `pause`: those steps repeat the action and the
/// positions of the pause's first step (so all but that first step are idle).
pub fn record_with_pause(
    dir: &Path,
    ep: &SyntheticEpisode,
    off: f32,
    pause: std::ops::Range<u64>,
) -> PathBuf {
    let (records, _) = ep.records();
    let t = ep.steps;
    let mut sink = McapSink::new(dir, "run", WriterOptions::default()).unwrap();
    for r in records {
        let r = match r {
            Record::Step(mut s) => {
                let k = if pause.contains(&s.step) {
                    pause.start
                } else {
                    s.step
                };
                s.action = action(k, t, off);
                let a = &s.action;
                s.state = (0..28)
                    .map(|j| if j < 14 { a[j] } else { 0.3 * a[j - 14] })
                    .collect();
                s.leader = a.clone();
                Record::Step(s)
            }
            Record::Frames(mut f) => {
                let phi = f.step as f32 / t as f32 + off;
                let mut frames = (*f.frames).clone();
                for (c, fr) in frames.iter_mut().enumerate() {
                    let (w, h) = (fr.width, fr.height);
                    let cx = ((phi.fract() * (w - 6) as f32) as usize + 3 * c) % (w - 6);
                    let cy = (h - 6) / 2;
                    for y in 0..h {
                        for x in 0..w {
                            let inside = (cx..cx + 6).contains(&x) && (cy..cy + 6).contains(&y);
                            let p = (y * w + x) * 3;
                            let v = if inside { 240 } else { 30 };
                            fr.rgb[p..p + 3].copy_from_slice(&[v, v, 60 + 40 * c as u8]);
                        }
                    }
                }
                f.frames = Arc::new(frames);
                Record::Frames(f)
            }
            other => other,
        };
        sink.write(&r).unwrap();
    }
    sink.close().unwrap();
    sink.path_of(ep.episode)
}

/// Two 60-step demonstrations (D(0), 2 cameras of 32x24) and the 15- and 20-step intervention
/// segments of one rollout (ΔD), planned with lambda_mix = 2/3; returns the manifest's path.
pub fn manifest(dir: &Path) -> PathBuf {
    let mut demos = Vec::new();
    for e in 0..2 {
        let mut d = SyntheticEpisode::demonstration();
        d.episode = e;
        d.seed = 7 + e;
        let off = 0.05 * e as f32;
        demos.push(Item::read(&record(&dir.join("demos"), &d, off)).unwrap());
    }
    let mut r = SyntheticEpisode::rollout();
    r.episode = 5;
    let rec = Recording::open(&record(&dir.join("rollouts"), &r, 0.02)).unwrap();
    let Extraction::Segments(segs) =
        extract(&rec, &dir.join("segments"), &ExtractOptions::default()).unwrap()
    else {
        panic!("no segments")
    };
    let segs: Vec<Item> = segs.iter().map(|s| Item::read(&s.path).unwrap()).collect();
    let m = plan(1, &demos, &segs, LAMBDA_MIX, Examples::EveryStep).unwrap();
    let path = dir.join("round1.json");
    std::fs::write(&path, m.to_json()).unwrap();
    path
}

/// Small, fast options: the recordings' own 24x32 size, H = 40, no augmentation, one thread
/// (tests run side by side).
pub fn options(head: HeadKind, manifest: &Path, out: &Path, steps: usize) -> TrainOptions {
    let mut o = TrainOptions::new(head, manifest.to_path_buf(), out.to_path_buf());
    o.image = (24, 32);
    o.steps = steps;
    o.batch = 16;
    o.augment_shift = 0;
    o.log_every = 10;
    o.threads = 1;
    o.python = std::env::var_os("AUTOINTERVENE_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("python3"));
    o
}
