//! Training time at the simulator's camera size, for BENCHMARKS.md: writes a synthetic round
//! (demonstrations of 3 cameras at 320x240, learnable contents as in the tests) and trains each
//! head with the defaults of `autointervene train` (96x128 input, batch 32, H = 40, D = 64).
//!
//! ```sh
//! source scripts/test-env.sh
//! cargo run --release -p training --example train_bench -- OUT_DIR [DEMOS=10] [STEPS=200] [HEADS=act,diffusion,flow_matching]
//! ```
//!
//! Prints one JSON report per head (`training::Report`: load, train, export and validation
//! seconds, losses).

#[path = "../tests/common/mod.rs"]
mod common;

use runtime::adapt::{plan, Examples, Item, LAMBDA_MIX};
use runtime::recording::synthetic::SyntheticEpisode;
use std::path::PathBuf;
use training::{train, HeadKind, TrainOptions};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = PathBuf::from(
        args.first()
            .expect("usage: train_bench OUT_DIR [DEMOS] [STEPS] [HEADS]"),
    );
    let demos: u64 = args.get(1).map_or(10, |s| s.parse().expect("DEMOS"));
    let steps: usize = args.get(2).map_or(200, |s| s.parse().expect("STEPS"));
    let heads = args
        .get(3)
        .map_or("act,diffusion,flow_matching", |s| s.as_str());
    let manifest = dir.join("round1.json");
    if !manifest.exists() {
        let t = std::time::Instant::now();
        let mut items = Vec::new();
        for e in 0..demos {
            let mut d = SyntheticEpisode::demonstration();
            d.episode = e;
            d.seed = 100 + e;
            d.cameras = vec!["overhead".into(), "left_wrist".into(), "right_wrist".into()];
            d.width = 320;
            d.height = 240;
            d.steps = 300;
            d.operator = std::iter::once(0..d.steps).collect();
            let path = common::record(&dir.join("demos"), &d, 0.03 * e as f32);
            items.push(Item::read(&path).unwrap());
        }
        let m = plan(1, &items, &[], LAMBDA_MIX, Examples::EveryStep).unwrap();
        std::fs::write(&manifest, m.to_json()).unwrap();
        eprintln!(
            "wrote {demos} demonstrations in {:.1} s",
            t.elapsed().as_secs_f64()
        );
    }
    for h in heads.split(',') {
        let head = HeadKind::parse(h).expect("head");
        let mut o = TrainOptions::new(head, manifest.clone(), dir.join(format!("pkg_{h}")));
        o.steps = steps;
        o.force = true;
        let r = train(&o, &|_| {}).unwrap();
        println!("{}", serde_json::to_string(&r).unwrap());
    }
}
