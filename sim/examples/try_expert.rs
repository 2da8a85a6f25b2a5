use robot::environment::Environment;
use sim::*;
fn main() {
    let task = TaskKind::from_name(&std::env::args().nth(1).unwrap_or("transfer".into())).unwrap();
    let pert = std::env::args()
        .nth(2)
        .and_then(|s| PerturbationKind::from_name(&s));
    let seeds: u64 = std::env::args()
        .nth(3)
        .map(|s| s.parse().unwrap())
        .unwrap_or(1);
    let mut cfg = SimConfig::new(task);
    cfg.render = false;
    if let Some(p) = pert {
        cfg.perturbation = PerturbationPlan::Always(p);
    }
    let t0 = std::time::Instant::now();
    let (mut env, mut rig) = build(&cfg).unwrap();
    eprintln!("built in {:?}", t0.elapsed());
    let mut ex = env.expert(ExpertMode::Demo);
    let mut ok = 0;
    for e in 0..seeds {
        let t0 = std::time::Instant::now();
        let setup = env.reset(e).unwrap();
        let r = sim::run::run_episode(
            &mut env,
            &mut rig,
            &mut ex,
            std::time::Duration::from_secs_f64(task.time_limit_s()),
            false,
        );
        if r.outcome.is_success() {
            ok += 1;
        }
        println!(
            "ep {e} {:?} {:.1}s sim in {:?} wall; {}",
            r.outcome,
            r.duration.as_secs_f64(),
            t0.elapsed(),
            setup.detail
        );
        for ev in &r.events {
            println!("   {:.2} {} {}", ev.time.as_secs_f64(), ev.kind, ev.detail);
        }
    }
    println!("{ok}/{seeds}");
}
