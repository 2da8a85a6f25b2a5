//! Fuzz targets for every reader of outside bytes (issue 15), one function per reader, shared by
//! the coverage-guided libFuzzer build (`fuzz/libfuzzer`, run by `scripts/fuzz.sh`) and the
//! stable regression and mutation tests (`fuzz/tests/corpus.rs`, part of `cargo test`).
//!
//! Each target hands the input to the reader and checks what the project promises about any
//! input, valid or not (the resource guarantee of README.md, "Hostile inputs"):
//! - no panic, no abort;
//! - a refusal is an error whose message stays short ([`MAX_ERROR_CHARS`]) whatever the input's
//!   size (echoed input is cut);
//! - the reader allocates at most [`ALLOC_MULTIPLE`] times the input's size plus
//!   [`ALLOC_SLACK`] bytes at its peak (counted by [`Counting`], when it is the global
//!   allocator; an input's claimed sizes never drive an allocation before they are checked);
//! - what is accepted is usable: a configuration that validates runs a monitor over a memory
//!   of its shape, a memory that opens answers a query, a CAN frame that decodes re-encodes.

#![warn(missing_docs)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

/// The longest error message a reader may give, in characters.
pub const MAX_ERROR_CHARS: usize = 2048;
/// Peak allocation per byte of input a reader may make (see [`ALLOC_SLACK`]).
pub const ALLOC_MULTIPLE: usize = 8;
/// Peak allocation a reader may make beyond [`ALLOC_MULTIPLE`] times its input (8 MiB: a
/// validated configuration's monitor over its test memory, thread-pool start-up).
pub const ALLOC_SLACK: usize = 8 << 20;

/// A global allocator that counts live bytes and their peak (install it with
/// `#[global_allocator] static A: fuzzing::Counting = fuzzing::Counting;`).
pub struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

fn grow(n: usize) {
    let now = LIVE.fetch_add(n, Ordering::Relaxed) + n;
    PEAK.fetch_max(now, Ordering::Relaxed);
}

// SAFETY: every call is forwarded to the system allocator; only counters are added.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            grow(layout.size());
        }
        p
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            grow(layout.size());
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            if new_size >= layout.size() {
                grow(new_size - layout.size());
            } else {
                LIVE.fetch_sub(layout.size() - new_size, Ordering::Relaxed);
            }
        }
        p
    }
}

/// Starts a peak measurement: returns the live bytes now, and resets the peak to them.
fn mark() -> usize {
    let live = LIVE.load(Ordering::Relaxed);
    PEAK.store(live, Ordering::Relaxed);
    live
}

/// Every reader of outside bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// A memory file (`Memory::from_bytes`, the checks of `Memory::open`); opened memories
    /// answer a query.
    Memory,
    /// A trajectory file (safetensors), as a memory input and as a query.
    Trajectory,
    /// The engine's TOML config (`[monitor]`, `[schedule]`, `[calibration]`); a valid one runs
    /// a monitor over a memory of its shape.
    Config,
    /// The deployment config (the engine's tables and `[runtime]`).
    DeployConfig,
    /// A thresholds JSON file.
    Thresholds,
    /// A policy package's `policy.toml`.
    PolicyToml,
    /// A policy observation file (safetensors).
    Observation,
    /// A CAN frame (id, flags, payload) through the PiPER protocol decoder, both MIT formats.
    CanFrame,
    /// A `candump -L` log line.
    CandumpLine,
    /// An episode recording (MCAP).
    Recording,
    /// An adaptation manifest (`adapt plan`'s JSON).
    Manifest,
}

impl Target {
    /// Every target, in a fixed order.
    pub const ALL: [Target; 11] = [
        Target::Memory,
        Target::Trajectory,
        Target::Config,
        Target::DeployConfig,
        Target::Thresholds,
        Target::PolicyToml,
        Target::Observation,
        Target::CanFrame,
        Target::CandumpLine,
        Target::Recording,
        Target::Manifest,
    ];

    /// The target's name (its corpus directory, `AUTOINTERVENE_FUZZ_TARGET`).
    pub fn name(self) -> &'static str {
        match self {
            Target::Memory => "memory",
            Target::Trajectory => "trajectory",
            Target::Config => "config",
            Target::DeployConfig => "deploy_config",
            Target::Thresholds => "thresholds",
            Target::PolicyToml => "policy_toml",
            Target::Observation => "observation",
            Target::CanFrame => "can_frame",
            Target::CandumpLine => "candump_line",
            Target::Recording => "recording",
            Target::Manifest => "manifest",
        }
    }

    /// The target of a name.
    pub fn from_name(name: &str) -> Option<Target> {
        Target::ALL.into_iter().find(|t| t.name() == name)
    }

    /// Whether the input is text (the mutator then also swaps tokens).
    pub fn is_text(self) -> bool {
        matches!(
            self,
            Target::Config
                | Target::DeployConfig
                | Target::Thresholds
                | Target::PolicyToml
                | Target::CandumpLine
                | Target::Manifest
        )
    }
}

/// What a run of a target found wrong (a panic is not caught here: it is the crash).
#[derive(Debug)]
pub struct Violation(pub String);

impl std::fmt::Display for Violation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

fn short(e: impl std::fmt::Display, what: &str) -> Result<bool, Violation> {
    let s = e.to_string();
    let n = s.chars().count();
    if n > MAX_ERROR_CHARS {
        let head: String = s.chars().take(200).collect();
        return Err(Violation(format!(
            "{what}: an error of {n} characters (more than {MAX_ERROR_CHARS}): {head}..."
        )));
    }
    Ok(false)
}

/// Runs `target` on `data` and checks the promises of the module docs (the peak allocation
/// when [`Counting`] is the global allocator); `Ok(true)` when the reader accepted the input,
/// `Ok(false)` when it refused it with a proper error.
pub fn check(target: Target, data: &[u8]) -> Result<bool, Violation> {
    let base = mark();
    let r = run(target, data);
    let peak = PEAK.load(Ordering::Relaxed).saturating_sub(base);
    let limit = ALLOC_MULTIPLE
        .saturating_mul(data.len())
        .saturating_add(ALLOC_SLACK);
    if peak > limit {
        return Err(Violation(format!(
            "{}: a {}-byte input made the reader allocate {peak} bytes at its peak (limit {limit})",
            target.name(),
            data.len()
        )));
    }
    r
}

fn text(data: &[u8]) -> Option<&str> {
    std::str::from_utf8(data).ok()
}

fn run(target: Target, data: &[u8]) -> Result<bool, Violation> {
    match target {
        Target::Memory => memory(data),
        Target::Trajectory => trajectory(data),
        Target::Config => match text(data) {
            Some(t) => config(t),
            None => Ok(false),
        },
        Target::DeployConfig => match text(data) {
            Some(t) => match runtime::config::DeployConfig::parse(t, "fuzz.toml") {
                Ok(c) => {
                    let _ = format!("{c:?}");
                    Ok(true)
                }
                Err(e) => short(e, "deploy config"),
            },
            None => Ok(false),
        },
        Target::Thresholds => match text(data) {
            Some(t) => match engine::Thresholds::parse(t, "fuzz.json") {
                Ok(th) => {
                    for m in [th.policy, th.operator] {
                        if !(m.visual_support.is_finite() && m.action_risk.is_finite()) {
                            return Err(Violation("thresholds: a non-finite value passed".into()));
                        }
                    }
                    Ok(true)
                }
                Err(e) => short(e, "thresholds"),
            },
            None => Ok(false),
        },
        Target::PolicyToml => match text(data) {
            Some(t) => {
                let dir = Path::new("/nonexistent-package");
                match policy_adapters::package::PackageConfig::parse(
                    t,
                    dir,
                    &dir.join("policy.toml"),
                ) {
                    Ok(c) => {
                        let _ = format!("{c:?}");
                        Ok(true)
                    }
                    Err(e) => short(e, "policy.toml"),
                }
            }
            None => Ok(false),
        },
        Target::Observation => {
            via_file(
                data,
                "o.safetensors",
                |p| match policy_adapters::io::read_observations(p) {
                    Ok(_) => Ok(true),
                    Err(e) => short(e, "observation"),
                },
            )
        }
        Target::CanFrame => can_frame(data),
        Target::CandumpLine => match text(data) {
            Some(t) => match robot::transport::candump::parse_line(t, "fuzz.log", 1) {
                Ok(rec) => {
                    // An accepted line prints as a line the parser reads back the same.
                    let again =
                        robot::transport::candump::parse_line(&rec.to_line(), "fuzz.log", 1)
                            .map_err(|e| {
                                Violation(format!(
                                    "candump: {t:?} parsed but its line did not: {e}"
                                ))
                            })?;
                    if again.to_line() != rec.to_line() {
                        return Err(Violation(format!(
                            "candump: {t:?} round-trips to {:?}",
                            again.to_line()
                        )));
                    }
                    Ok(true)
                }
                Err(e) => short(e, "candump line"),
            },
            None => Ok(false),
        },
        Target::Recording => via_file(data, "r.mcap", |p| {
            match runtime::recording::Recording::open(p) {
                Ok(rec) => {
                    // Decoding the frames is part of reading a recording.
                    match rec.frames(0..u64::MAX) {
                        Ok(frames) => {
                            for f in frames {
                                if let Err(e) = f {
                                    short(e, "recording frame")?;
                                }
                            }
                            Ok(true)
                        }
                        Err(e) => short(e, "recording frames"),
                    }
                }
                Err(e) => short(e, "recording"),
            }
        }),
        Target::Manifest => match runtime::adapt::Manifest::parse(data, "fuzz.json") {
            Ok(m) => {
                let _ = m.to_json();
                Ok(true)
            }
            Err(e) => short(e, "manifest"),
        },
    }
}

/// Runs `f` on `data` written to a file in a private directory (readers that take a path).
fn via_file(
    data: &[u8],
    name: &str,
    f: impl FnOnce(&Path) -> Result<bool, Violation>,
) -> Result<bool, Violation> {
    thread_local! {
        static DIR: std::path::PathBuf = {
            let base = if Path::new("/dev/shm").is_dir() { "/dev/shm" } else { "/tmp" };
            let d = Path::new(base).join(format!("autointervene-fuzz-{}", std::process::id()));
            std::fs::create_dir_all(&d).expect("fuzz scratch directory");
            d
        };
    }
    let path = DIR.with(|d| d.join(name));
    std::fs::write(&path, data).map_err(|e| Violation(format!("scratch file: {e}")))?;
    let r = f(&path);
    let _ = std::fs::remove_file(&path);
    r
}

fn memory(data: &[u8]) -> Result<bool, Violation> {
    match engine::Memory::from_bytes(data) {
        Ok(m) => {
            let _ = m.summary();
            query_memory(Arc::new(m), None)
        }
        Err(e) => short(e, "memory"),
    }
}

/// One evaluation in each mode against `memory` with the paper's monitor (or `cfg`).
fn query_memory(
    memory: Arc<engine::Memory>,
    cfg: Option<&engine::config::MonitorConfig>,
) -> Result<bool, Violation> {
    use engine::monitor::ModeThresholds;
    use engine::{CpuBackend, CpuOptions, HandoffMonitor, Mode, Monitor, Thresholds};
    let (views, h, a) = (memory.views(), memory.chunk_steps(), memory.action_dim());
    let cfg = match cfg {
        Some(c) => c.clone(),
        None => {
            // The paper's counts over one group of every action dimension.
            let mut c = engine::Config::parse("", "paper")
                .expect("the paper's config")
                .monitor;
            c.views = views;
            c.chunk_steps = h;
            c.groups = vec![engine::config::ActionGroup {
                name: "all".into(),
                dims: [0, a],
            }];
            c
        }
    };
    let backend = CpuBackend::new(
        memory.clone(),
        CpuOptions {
            threads: 1,
            ..CpuOptions::default()
        },
    )
    .map_err(|e| Violation(format!("cpu backend refused an opened memory: {e}")))?;
    let th = Thresholds {
        policy: ModeThresholds {
            visual_support: 0.5,
            action_risk: 0.5,
            samples: 1,
        },
        operator: ModeThresholds {
            visual_support: 0.5,
            action_risk: 0.5,
            samples: 1,
        },
    };
    let mut mon = match Monitor::new(Box::new(backend), &cfg, Some(th), Mode::Policy) {
        Ok(m) => m,
        // A memory whose shape the config does not fit (e.g. A = 1 with the paper's groups).
        Err(e) => return short(e, "monitor"),
    };
    let mut q = mon.new_query();
    let dim = memory.dim();
    let emb: Vec<f32> = (0..views * dim).map(|i| ((i % 7) as f32) - 3.0).collect();
    let chunk: Vec<f32> = (0..h * a).map(|i| ((i % 5) as f32) * 0.1).collect();
    q.set(&emb, &chunk).map_err(|e| {
        Violation(format!(
            "a query of the memory's own shape was refused: {e}"
        ))
    })?;
    for step in [30u64, 36, 42] {
        if let Err(e) = mon.evaluate(&q, step) {
            short(e, "evaluate")?;
        }
    }
    mon.force_authority(Mode::Operator);
    for step in [43u64, 44] {
        if let Err(e) = mon.evaluate(&q, step) {
            short(e, "evaluate")?;
        }
    }
    Ok(true)
}

fn trajectory(data: &[u8]) -> Result<bool, Violation> {
    use engine::trajectory::Role;
    let mut accepted = false;
    for role in [Role::Memory, Role::Query { chunk_steps: 4 }] {
        match engine::Trajectory::from_bytes(data, Path::new("fuzz.safetensors"), role) {
            Ok(t) => {
                // What validates holds finite values of the shape it claims.
                if t.embeddings.len() != t.steps * t.views * t.dim {
                    return Err(Violation("trajectory: embeddings of another shape".into()));
                }
                accepted = true;
            }
            Err(e) => {
                short(e, "trajectory")?;
            }
        }
    }
    Ok(accepted)
}

fn config(text: &str) -> Result<bool, Violation> {
    let c = match engine::Config::parse(text, "fuzz.toml") {
        Ok(c) => c,
        Err(e) => return short(e, "config"),
    };
    // A validated config runs: a monitor over a small memory of its shape (a few steps per
    // trajectory; the counts k, j, b, m, w bound only what is retrieved, never what is
    // allocated up front beyond the memory's size).
    let m = &c.monitor;
    let a = m.groups.iter().map(|g| g.dims[1]).max().unwrap_or(1).max(1);
    if m.views > 8 || m.chunk_steps > 256 || a > 64 {
        return Ok(true); // valid, but too big a test memory for one fuzz iteration
    }
    let spec = engine::synthetic::Spec {
        trajectories: 2,
        steps: m.chunk_steps + 6,
        views: m.views,
        dim: 4,
        action_dim: a,
        ..Default::default()
    };
    let ts = engine::synthetic::trajectories(&spec);
    let mem = engine::Memory::build(
        &ts,
        engine::memory::BuildOptions {
            chunk_steps: m.chunk_steps,
            dtype: engine::Dtype::F32,
            shard_entries: None,
            compact: false,
        },
    )
    .map_err(|e| Violation(format!("test memory for a valid config: {e}")))?;
    query_memory(Arc::new(mem), Some(m))
}

fn can_frame(data: &[u8]) -> Result<bool, Violation> {
    use robot::protocol::mit::MitFormat;
    if data.len() < 5 {
        return Ok(false);
    }
    let id = u32::from_le_bytes([data[0], data[1], data[2], data[3]]);
    let flags = data[4];
    let payload = &data[5..data.len().min(13)];
    let frame = match robot::CanFrame::with_flags(id, flags & 1 != 0, flags & 2 != 0, payload) {
        Ok(f) => f,
        Err(e) => return short(e, "can frame"),
    };
    for mit in [MitFormat::Legacy, MitFormat::V188] {
        if let Err(e) = robot::protocol::decode(&frame, mit) {
            short(e, "decode")?;
        }
    }
    Ok(true)
}

// ----- seeds and mutation (the stable tests; the libFuzzer build has its own mutator) -------

/// A small deterministic generator (splitmix64).
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator for `seed`.
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// A number below `n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

/// Values that break size arithmetic, as text and as little-endian bytes.
const INTERESTING: [u64; 10] = [
    0,
    1,
    0x7F,
    0xFFFF,
    0x1_0000,
    0x7FFF_FFFF,
    0xFFFF_FFFF,
    0x1_0000_0000,
    0x7FFF_FFFF_FFFF_FFFF,
    u64::MAX,
];

const TOKENS: [&str; 14] = [
    "4294967296",
    "9223372036854775807",
    "18446744073709551616",
    "-1",
    "0",
    "nan",
    "inf",
    "-inf",
    "1e308",
    "\"\"",
    "[]",
    "{}",
    "\n",
    "[[",
];

/// One structure-aware mutation of `seed`: bit flips, truncation, a size-breaking integer
/// written over a field (bytes) or a number (text), duplicated or deleted ranges, tokens
/// swapped in.
pub fn mutate(target: Target, seed: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut v = seed.to_vec();
    let rounds = 1 + rng.below(4);
    for _ in 0..rounds {
        let n = v.len();
        match rng.below(if target.is_text() { 7 } else { 5 }) {
            0 if n > 0 => {
                let i = rng.below(n);
                v[i] ^= 1 << rng.below(8);
            }
            1 if n > 0 => v.truncate(rng.below(n)),
            2 if n >= 8 => {
                // An integer field, at an aligned offset near the start (headers) or anywhere.
                let x = INTERESTING[rng.below(INTERESTING.len())];
                let width = [1usize, 2, 4, 8][rng.below(4)];
                let span = if rng.below(2) == 0 { n.min(256) } else { n };
                let i = (rng.below(span.saturating_sub(width) + 1) / width) * width;
                if i + width <= n {
                    v[i..i + width].copy_from_slice(&x.to_le_bytes()[..width]);
                }
            }
            3 if n > 0 => {
                let a = rng.below(n);
                let b = (a + 1 + rng.below(64)).min(n);
                let piece = v[a..b].to_vec();
                let at = rng.below(n + 1);
                v.splice(at..at, piece);
            }
            4 if n > 0 => {
                let a = rng.below(n);
                let b = (a + 1 + rng.below(64)).min(n);
                v.drain(a..b);
            }
            5 => {
                // Replace a number in the text with a size-breaking one.
                let digits: Vec<usize> = (0..n).filter(|&i| v[i].is_ascii_digit()).collect();
                if let Some(&i) = digits.get(rng.below(digits.len().max(1))) {
                    let mut j = i;
                    while j < n && (v[j].is_ascii_digit() || v[j] == b'.') {
                        j += 1;
                    }
                    let tok = TOKENS[rng.below(TOKENS.len())].as_bytes().to_vec();
                    v.splice(i..j, tok);
                }
            }
            6 => {
                let tok = TOKENS[rng.below(TOKENS.len())].as_bytes().to_vec();
                let at = rng.below(n + 1);
                v.splice(at..at, tok);
            }
            _ => {}
        }
    }
    v
}

/// The committed corpus of a target: `fuzz/corpus/<name>/*` (made by `fuzz-corpus`), and the
/// inputs of every crash found so far, `fuzz/regressions/<name>/*`.
pub fn committed_inputs(target: Target) -> Vec<(std::path::PathBuf, Vec<u8>)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut out = Vec::new();
    for dir in ["corpus", "regressions"] {
        let d = root.join(dir).join(target.name());
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        let mut paths: Vec<_> = entries.map(|e| e.expect("corpus entry").path()).collect();
        paths.sort();
        for p in paths {
            if p.is_file() && p.file_name().is_none_or(|n| n != "README.md") {
                let bytes = std::fs::read(&p).expect("corpus file");
                out.push((p, bytes));
            }
        }
    }
    out
}
