//! The fuzz targets on stable, in `cargo test`: every committed corpus input and every kept
//! crash (`fuzz/regressions/`), then a bounded structure-aware mutation run per target (seeded,
//! so a failure reproduces), all under the counting allocator, so the resource guarantee
//! (peak allocation at most 8x the input plus 8 MiB, short errors) is checked on each input.
//! One test function: the allocation counters are global.

use fuzzing::{check, committed_inputs, mutate, Counting, Rng, Target};

#[global_allocator]
static ALLOC: Counting = Counting;

/// Mutations per target and seed input (`AUTOINTERVENE_FUZZ_MUTATIONS` overrides).
const MUTATIONS: usize = 3000;

#[test]
fn every_reader_survives_its_corpus_its_regressions_and_mutations() {
    let per_seed = std::env::var("AUTOINTERVENE_FUZZ_MUTATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(MUTATIONS);
    let mut failures = Vec::new();
    for target in Target::ALL {
        let inputs = committed_inputs(target);
        assert!(
            inputs
                .iter()
                .any(|(p, _)| p.components().any(|c| c.as_os_str() == "corpus")),
            "{}: no committed corpus (run `cargo run -p fuzzing --bin fuzz-corpus`)",
            target.name()
        );
        let mut rng = Rng::new(0x5EED ^ target as u64);
        let (mut runs, mut accepted) = (0usize, 0usize);
        let start = std::time::Instant::now();
        for (path, bytes) in &inputs {
            let seed = path.components().any(|c| c.as_os_str() == "corpus");
            match check(target, bytes) {
                Ok(true) => {}
                // Kept crash inputs are malformed: refused with a proper error is the fix.
                Ok(false) if !seed => {}
                Ok(false) => failures.push(format!(
                    "{}: a corpus input is refused (the corpus holds valid inputs)",
                    path.display()
                )),
                Err(v) => failures.push(format!("{}: {v}", path.display())),
            }
            for i in 0..per_seed {
                let m = mutate(target, bytes, &mut rng);
                runs += 1;
                let t0 = std::time::Instant::now();
                let r = check(target, &m);
                // A hang guard, not a speed target: libFuzzer's -timeout in scripts/fuzz.sh.
                if t0.elapsed() > std::time::Duration::from_secs(10) {
                    failures.push(format!(
                        "{} mutation {i}: {:.1} s for a {}-byte input",
                        path.display(),
                        t0.elapsed().as_secs_f64(),
                        m.len()
                    ));
                }
                accepted += usize::from(matches!(r, Ok(true)));
                if let Err(v) = r {
                    let keep = std::env::temp_dir().join(format!(
                        "fuzz-{}-{}-{i}.bin",
                        target.name(),
                        path.file_name().unwrap().to_string_lossy()
                    ));
                    let _ = std::fs::write(&keep, &m);
                    failures.push(format!(
                        "{} mutation {i} (kept as {}): {v}",
                        path.display(),
                        keep.display()
                    ));
                }
            }
        }
        eprintln!(
            "{:>14}: {} committed inputs, {runs} mutations ({accepted} accepted) in {:.2} s",
            target.name(),
            inputs.len(),
            start.elapsed().as_secs_f64()
        );
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
