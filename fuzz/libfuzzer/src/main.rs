//! One libFuzzer binary for every target: `AUTOINTERVENE_FUZZ_TARGET=<name>` picks it (the
//! names of `fuzzing::Target`); `scripts/fuzz.sh` runs each in turn. A violation of the
//! harness's checks is a panic, which libFuzzer reports as a crash and saves the input.

#![no_main]

use fuzzing::{check, Counting, Target};
use std::sync::OnceLock;

#[global_allocator]
static ALLOC: Counting = Counting;

fn target() -> Target {
    static T: OnceLock<Target> = OnceLock::new();
    *T.get_or_init(|| {
        let name = std::env::var("AUTOINTERVENE_FUZZ_TARGET").unwrap_or_default();
        Target::from_name(&name).unwrap_or_else(|| {
            let all: Vec<&str> = Target::ALL.iter().map(|t| t.name()).collect();
            panic!("AUTOINTERVENE_FUZZ_TARGET={name:?}: not one of {all:?}")
        })
    })
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if let Err(v) = check(target(), data) {
        panic!("{v}");
    }
});
