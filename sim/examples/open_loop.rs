//! The phenomenon the method needs: a "policy" that replays the nominal demonstration's
//! actions open loop completes the nominal scene and fails under the box shift and the lowered
//! object. `cargo run --release -p sim --example open_loop -- [EPISODES]` prints, per task and
//! perturbation, how many replays succeed (episodes 0..EPISODES of seed 0; each replays the
//! expert's demonstration of the same layout without the perturbation).
use robot::environment::Environment;
use robot::operator::SilentOperator;
use sim::*;
use std::time::Duration;

fn main() {
    let n: u64 = std::env::args()
        .nth(1)
        .map(|s| s.parse().expect("EPISODES"))
        .unwrap_or(4);
    let perts = [
        None,
        Some(PerturbationKind::BoxShift),
        Some(PerturbationKind::LoweredObject),
    ];
    for task in TaskKind::ALL {
        let limit = Duration::from_secs_f64(task.time_limit_s());
        let mut ok = [0; 3];
        let mut demos_ok = 0;
        for e in 0..n {
            let mut cfg = SimConfig::new(task);
            cfg.render = false;
            let (mut env, mut rig) = build(&cfg).unwrap();
            env.reset(e).unwrap();
            let mut ex = env.expert(ExpertMode::Demo);
            let demo = sim::run::run_episode(&mut env, &mut rig, &mut ex, limit, false);
            if !demo.outcome.is_success() {
                continue;
            }
            demos_ok += 1;
            for (k, p) in perts.iter().enumerate() {
                let mut c = cfg.clone();
                c.perturbation = p.map_or(PerturbationPlan::None, PerturbationPlan::Always);
                let (mut env, mut rig) = build(&c).unwrap();
                env.reset(e).unwrap();
                let r = sim::run::replay_episode(
                    &mut env,
                    &mut rig,
                    &mut SilentOperator,
                    &demo.actions,
                    limit,
                );
                if r.outcome.is_success() {
                    ok[k] += 1;
                }
                let seen = r.events.iter().any(|e| e.kind == "failure_visible");
                println!(
                    "{} ep {e} {:<14} replay {:?} (failure visible: {seen})",
                    task.name(),
                    p.map_or("nominal", |p| p.name()),
                    r.outcome
                );
            }
        }
        println!(
            "{}: open-loop replay succeeds nominal {}/{demos_ok}, box shift {}/{demos_ok}, lowered object {}/{demos_ok}",
            task.name(),
            ok[0],
            ok[1],
            ok[2]
        );
    }
}
