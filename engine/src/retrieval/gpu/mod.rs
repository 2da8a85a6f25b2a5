//! The wgpu retrieval backend: the memory resident on a GPU, scanned by WGSL compute kernels
//! (`shaders` crate), top-K selected on the device.
//!
//! # What runs where
//!
//! - **Residency** (`resident.rs`): the embeddings live on the device in chunks sized from the
//!   adapter's limits (one buffer and one storage binding each), uploaded once; [`sync`]
//!   uploads only appended entries.
//! - **Single queries and small batches**: the scope is cut into tasks inside chunks
//!   (`plan.rs`); the scan kernel scores each task's entries against one query (min
//!   cross-view cosine, f32 accumulation) and keeps the task's best `k` in workgroup memory;
//!   the merge kernel combines the tasks' lists (in a tree when there are many) into the final
//!   `k` per query or segment. Only those `k` hits per query are read back.
//! - **Large batches** (calibration, `>= gemm_min_queries` queries): the gemm kernel computes
//!   a tiled matrix product per view with the minimum over views fused in, into a score
//!   matrix of at most `score_matrix_bytes`; the select kernel reduces each row to per-task
//!   lists; the merge kernel as above.
//! - Everything of one call is recorded in one command buffer and one submission.
//!
//! The f64 rescoring of the candidates and the per-group action distances (SPEC section 3,
//! steps 3-6) stay on the host: they touch `2K = 32` candidates and `K = 16` neighbours' actions,
//! about 0.2 ms, the same behind either backend (measured in BENCHMARKS.md), while moving them
//! to the device would add an upload of the action rows and save at most that.
//!
//! # Failures
//!
//! Every call runs inside wgpu error scopes and checks for a lost device; a validation error,
//! an out-of-memory or a lost device is returned as [`RetrievalError::Backend`] and nothing of
//! that call is returned as a result. [`super::select::FallbackBackend`] turns such an error
//! into a logged switch to the CPU backend under `--backend auto`.
//!
//! [`sync`]: RetrievalBackend::sync

mod device;
mod kernels;
mod plan;
mod resident;

use std::ops::Range;
use std::sync::Arc;

use bytemuck::{Pod, Zeroable};

pub use device::{copy_bandwidth, list_adapters, AdapterSummary, CopyBandwidth};
pub use kernels::RowFormat;

use super::{Hit, RetrievalBackend, RetrievalError, Scope};
use crate::memory::{Dtype, Memory};
use device::Context;
use kernels::Kernels;
use plan::{GemmPlan, GroupDesc, ScanPlan, Task};
use resident::{padded_dim, Resident};

/// The largest `k` the device selection supports.
pub const MAX_K: usize = shaders::KMAX;

/// Lists merged by one merge workgroup; groups with more are merged in a tree.
const MERGE_FANIN: u32 = 64;
/// Bytes between dynamic uniform offsets (WebGPU guarantees alignment needs at most 256).
const PARAMS_STRIDE: u64 = 256;
/// Bytes of one parameter block.
const PARAMS_SIZE: u64 = 32;
/// Rows per gemm tile side.
const GEMM_TILE: u32 = 64;

/// Errors of the GPU backend (converted to [`RetrievalError::Backend`] at the trait).
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No adapter matched.
    #[error("found no {wanted} (adapters: {}){}", if found.is_empty() { "none".to_string() } else { found.join(", ") }, if found.is_empty() { "; without a GPU, Mesa's software Vulkan driver lavapipe gives one (Debian/Ubuntu package mesa-vulkan-drivers)" } else { "" })]
    NoAdapter {
        /// What was looked for.
        wanted: String,
        /// Every adapter present.
        found: Vec<String>,
    },
    /// The adapter refused a device.
    #[error("cannot open a device on {adapter}: {message}")]
    Device {
        /// Adapter.
        adapter: String,
        /// wgpu's message.
        message: String,
    },
    /// Something does not fit the adapter's limits.
    #[error("{what} needs {bytes} bytes, the adapter allows {limit}")]
    TooLarge {
        /// What.
        what: String,
        /// Bytes needed.
        bytes: u64,
        /// The limit.
        limit: u64,
    },
    /// `k` above [`MAX_K`].
    #[error("k = {k} exceeds the {max} the device selection supports")]
    KTooLarge {
        /// Requested.
        k: usize,
        /// [`MAX_K`].
        max: usize,
    },
    /// The device ran out of memory.
    #[error("out of device memory while {context}: {message}")]
    OutOfMemory {
        /// What was being done.
        context: String,
        /// wgpu's message.
        message: String,
    },
    /// The device was lost (driver reset, removal, `destroy`).
    #[error("the device was lost: {reason}")]
    DeviceLost {
        /// wgpu's reason.
        reason: String,
    },
    /// A validation or internal error, or a failed wait or read-back.
    #[error("device error while {context}: {message}")]
    Failed {
        /// What was being done.
        context: String,
        /// wgpu's message.
        message: String,
    },
    /// A memory this backend cannot follow with `sync`.
    #[error("sync needs a memory that extends the current one: {0}")]
    NotAnExtension(String),
}

impl From<GpuError> for RetrievalError {
    fn from(e: GpuError) -> Self {
        RetrievalError::Backend {
            backend: "gpu".into(),
            message: e.to_string(),
        }
    }
}

/// Options of the GPU backend.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GpuOptions {
    /// Use the first adapter whose name contains this (case-insensitive); `None`: the best.
    pub adapter: Option<String>,
    /// Accept a software adapter (lavapipe/llvmpipe) when no hardware one matches.
    pub allow_software: bool,
    /// Read f16 storage as native f16 where the adapter has `shader-f16`; `false` forces the
    /// packed-u32 fallback (also what adapters without the feature get).
    pub shader_f16: bool,
    /// Reduce with subgroup operations in the scan kernel where the adapter has `subgroups`;
    /// `false` forces the workgroup-memory variant (also what adapters without it get).
    pub subgroups: bool,
    /// Cap on one chunk's bytes below the adapter's limits (tests force tiny chunks).
    pub max_chunk_bytes: Option<u64>,
    /// Entries per scan task; `None` picks from the scope size (about 2048 tasks per query,
    /// 256 to 16384 entries each).
    pub task_entries: Option<u32>,
    /// Batches of at least this many queries take the gemm path.
    pub gemm_min_queries: usize,
    /// Cap on the batched path's score matrix.
    pub score_matrix_bytes: u64,
    /// Compile kernels without runtime bounds checks (faster; see `kernels.rs`).
    pub trusted_shaders: bool,
    /// Certified pruning in the scan kernels: view 0 of each entry is scored first, and an
    /// entry whose running minimum falls below the caller's floor
    /// ([`RetrievalBackend::top_k_above`]) or its workgroup's current `k`-th best is not read
    /// further. The answer is the full scan's; `false` reads every view of every entry.
    pub prune: bool,
}

impl Default for GpuOptions {
    fn default() -> Self {
        Self {
            adapter: None,
            allow_software: true,
            shader_f16: true,
            subgroups: true,
            max_chunk_bytes: None,
            task_entries: None,
            gemm_min_queries: 64,
            score_matrix_bytes: 256 << 20,
            trusted_shaders: false,
            prune: true,
        }
    }
}

/// Uniform parameters of a scan or select dispatch (`ScanParams` / `SelectParams`).
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct ListParams {
    task_base: u32,
    n_tasks: u32,
    q_base: u32,
    lists_per_query: u32,
    k: u32,
    stride: u32,
    pad: [u32; 2],
}

/// Uniform parameters of a gemm dispatch (`GemmParams`).
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct GemmParams {
    row_start: u32,
    n_rows: u32,
    cap: u32,
    q_base: u32,
    n_q: u32,
    col_base: u32,
    stride: u32,
    pad: u32,
}

/// Uniform parameters of a merge dispatch (`MergeParams`).
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct MergeParams {
    group_base: u32,
    n_groups: u32,
    k: u32,
    pad: [u32; 5],
}

/// A hit as the kernels write it.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct RawHit {
    score: f32,
    entry: u32,
}

const NO_ENTRY: u32 = u32::MAX;

/// A device buffer that grows on demand (never shrinks).
struct Grow {
    label: &'static str,
    usage: wgpu::BufferUsages,
    buffer: Option<wgpu::Buffer>,
}

impl Grow {
    fn new(label: &'static str, usage: wgpu::BufferUsages) -> Self {
        Self {
            label,
            usage,
            buffer: None,
        }
    }

    /// The buffer, at least `size` bytes (`limit`: the most it may be).
    fn get(&mut self, ctx: &Context, size: u64, limit: u64) -> Result<&wgpu::Buffer, GpuError> {
        let size = size.max(256).div_ceil(4) * 4;
        if size > limit {
            return Err(GpuError::TooLarge {
                what: format!("the {} buffer", self.label),
                bytes: size,
                limit,
            });
        }
        if self.buffer.as_ref().is_none_or(|b| b.size() < size) {
            let grown = size
                .max(self.buffer.as_ref().map_or(0, |b| b.size() * 2))
                .min(limit);
            let grown = grown.max(size).div_ceil(4) * 4;
            self.buffer = None;
            let buffer = ctx.scoped(&format!("allocating the {} buffer", self.label), || {
                Ok(ctx.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(self.label),
                    size: grown,
                    usage: self.usage,
                    mapped_at_creation: false,
                }))
            })?;
            self.buffer = Some(buffer);
        }
        Ok(self.buffer.as_ref().expect("allocated above"))
    }
}

/// Per-call scratch buffers.
struct Buffers {
    params: Grow,
    queries: Grow,
    tasks: Grow,
    groups: Grow,
    lists: Grow,
    lists2: Grow,
    merged: Grow,
    scores: Grow,
    readback: Grow,
}

impl Buffers {
    fn new() -> Self {
        use wgpu::BufferUsages as U;
        let storage = U::STORAGE | U::COPY_DST;
        Self {
            params: Grow::new("parameters", U::UNIFORM | U::COPY_DST),
            queries: Grow::new("queries", storage),
            tasks: Grow::new("tasks", storage),
            groups: Grow::new("merge groups", storage),
            lists: Grow::new("candidate lists", U::STORAGE),
            lists2: Grow::new("merge lists", U::STORAGE),
            merged: Grow::new("results", U::STORAGE | U::COPY_SRC),
            scores: Grow::new("score matrix", U::STORAGE),
            readback: Grow::new("read-back", U::MAP_READ | U::COPY_DST),
        }
    }
}

/// Everything one submission does, recorded before buffers are bound.
#[derive(Default)]
struct Recording {
    params: Vec<u8>,
    queries: Vec<f32>,
    tasks: Vec<Task>,
    groups: Vec<GroupDesc>,
    ops: Vec<Op>,
    lists_hits: u64,
    lists2_hits: u64,
    merged_hits: u64,
    scores_bytes: u64,
}

enum Op {
    Scan {
        chunk: u32,
        params: u32,
        x: u32,
        y: u32,
    },
    Gemm {
        chunk: u32,
        params: u32,
        x: u32,
        y: u32,
    },
    Select {
        params: u32,
        x: u32,
        y: u32,
    },
    Merge {
        params: u32,
        x: u32,
        src: u8,
        dst: u8,
    },
}

impl Recording {
    /// Empties the recording, keeping its allocations for the next call.
    fn clear(&mut self) {
        self.params.clear();
        self.queries.clear();
        self.tasks.clear();
        self.groups.clear();
        self.ops.clear();
        self.lists_hits = 0;
        self.lists2_hits = 0;
        self.merged_hits = 0;
        self.scores_bytes = 0;
    }

    fn push_params<T: Pod>(&mut self, p: &T) -> u32 {
        let slot = (self.params.len() as u64 / PARAMS_STRIDE) as u32;
        let bytes = bytemuck::bytes_of(p);
        self.params.extend_from_slice(bytes);
        self.params
            .resize(((slot as u64 + 1) * PARAMS_STRIDE) as usize, 0);
        slot
    }
}

/// The GPU retrieval backend (see the module docs).
pub struct GpuBackend {
    memory: Arc<Memory>,
    ctx: Context,
    kernels: Kernels,
    resident: Resident,
    format: RowFormat,
    options: GpuOptions,
    bufs: Buffers,
    rec: Recording,
    raw: Vec<RawHit>,
}

impl GpuBackend {
    /// Opens an adapter, compiles the kernels and uploads `memory`.
    pub fn new(memory: Arc<Memory>, options: GpuOptions) -> Result<Self, GpuError> {
        let want_f16 = options.shader_f16 && memory.dtype() == Dtype::F16;
        let ctx = Context::open(
            options.adapter.as_deref(),
            options.allow_software,
            want_f16,
            options.subgroups,
        )?;
        let format = match memory.dtype() {
            Dtype::F32 => RowFormat::F32,
            Dtype::F16 if ctx.shader_f16 => RowFormat::F16,
            Dtype::F16 => RowFormat::F16Packed,
        };
        let blocks = (padded_dim(memory.dim()) / 8) as u32;
        let lanes = blocks.next_power_of_two().clamp(1, 32);
        let kernels = Kernels::new(
            &ctx,
            format,
            blocks,
            memory.views() as u32,
            lanes,
            ctx.subgroups,
            options.trusted_shaders,
        )?;
        let resident = Resident::new(&ctx, &memory, options.max_chunk_bytes)?;
        tracing::info!(
            adapter = %ctx.adapter,
            format = %format,
            chunks = resident.chunks.len(),
            chunk_rows = resident.chunk_rows,
            bytes = resident.device_bytes(),
            "gpu retrieval backend ready"
        );
        Ok(Self {
            memory,
            ctx,
            kernels,
            resident,
            format,
            options,
            bufs: Buffers::new(),
            rec: Recording::default(),
            raw: Vec::new(),
        })
    }

    /// The adapter in use.
    pub fn adapter(&self) -> &AdapterSummary {
        &self.ctx.adapter
    }

    /// How the kernels read the stored rows.
    pub fn row_format(&self) -> RowFormat {
        self.format
    }

    /// Whether the scan kernel reduces with subgroup operations.
    pub fn uses_subgroups(&self) -> bool {
        self.ctx.subgroups
    }

    /// Device chunks holding the memory, and entries per full chunk.
    pub fn chunks(&self) -> (usize, u32) {
        (self.resident.chunks.len(), self.resident.chunk_rows)
    }

    /// Bytes of embeddings resident on the device.
    pub fn resident_bytes(&self) -> u64 {
        self.resident.device_bytes()
    }

    /// Destroys the device, as a driver reset would: every later call fails with a
    /// device-lost error. For tests of the failure path and of the CPU fall-back.
    pub fn lose_device(&mut self) {
        self.ctx.device.destroy();
        let _ = self.ctx.wait();
    }

    fn max_binding(&self) -> u64 {
        self.ctx
            .limits
            .max_storage_buffer_binding_size
            .min(self.ctx.limits.max_buffer_size)
            .min((1 << 31) - 1)
    }

    fn check(&self, queries: &[f32], ranges: &[Range<u32>]) -> Result<usize, RetrievalError> {
        super::check_request(&self.memory, queries, ranges)
    }

    fn task_entries(&self, count: usize) -> u32 {
        self.options
            .task_entries
            .unwrap_or_else(|| ((count / 2048).div_ceil(64) * 64).clamp(256, 16384) as u32)
            .max(1)
    }

    /// Appends queries `[n][C][D]` to the recording, padded to `D_pad`.
    fn push_queries(&mut self, queries: &[f32]) {
        let (d, dpad) = (self.memory.dim(), self.resident.dpad);
        for row in queries.chunks_exact(d) {
            self.rec.queries.extend_from_slice(row);
            self.rec.queries.extend(std::iter::repeat_n(0.0, dpad - d));
        }
    }

    /// Plans merge passes over `groups` (lists in `lists`, `(first, n)`; result list `i` of
    /// `merged` for group `i`), as a tree of fan-in [`MERGE_FANIN`].
    fn plan_merge(&mut self, groups: &[(u32, u32)], k: u32) {
        let mut level: Vec<(u32, u32)> = groups.to_vec();
        let mut src = 0u8;
        loop {
            let last = level.iter().all(|&(_, n)| n <= MERGE_FANIN);
            let dst = if last {
                2
            } else if src == 1 {
                0
            } else {
                1
            };
            let group_base = self.rec.groups.len() as u32;
            let mut next = Vec::with_capacity(level.len());
            let mut out = 0u32;
            for (gi, &(first, n)) in level.iter().enumerate() {
                if last {
                    self.rec.groups.push(GroupDesc {
                        list_start: first,
                        n_lists: n,
                        out: gi as u32,
                        pad: 0,
                    });
                } else {
                    let start = out;
                    let mut s = 0;
                    while s < n.max(1) {
                        let m = (n - s.min(n)).min(MERGE_FANIN);
                        self.rec.groups.push(GroupDesc {
                            list_start: first + s,
                            n_lists: m,
                            out,
                            pad: 0,
                        });
                        out += 1;
                        s += MERGE_FANIN;
                    }
                    next.push((start, out - start));
                }
            }
            let n_groups = self.rec.groups.len() as u32 - group_base;
            let max_x = self.ctx.limits.max_compute_workgroups_per_dimension;
            let mut g = 0;
            while g < n_groups {
                let x = (n_groups - g).min(max_x);
                let params = self.rec.push_params(&MergeParams {
                    group_base: group_base + g,
                    n_groups: x,
                    k,
                    pad: [0; 5],
                });
                self.rec.ops.push(Op::Merge {
                    params,
                    x,
                    src,
                    dst,
                });
                g += x;
            }
            let hits = out as u64 * k as u64;
            match dst {
                0 => self.rec.lists_hits = self.rec.lists_hits.max(hits),
                1 => self.rec.lists2_hits = self.rec.lists2_hits.max(hits),
                _ => {
                    self.rec.merged_hits = level.len() as u64 * k as u64;
                    return;
                }
            }
            level = next;
            src = dst;
        }
    }

    /// Records the scan path for `nq` queries over `groups` of ranges; result list
    /// `q * groups + g` holds query `q`'s best `k` of group `g`.
    /// `floor`: entries below it may be left out (`-inf`: none).
    fn record_scan(
        &mut self,
        queries: &[f32],
        nq: usize,
        groups: &[&[Range<u32>]],
        k: u32,
        floor: f32,
    ) {
        self.rec.clear();
        self.push_queries(queries);
        let count: usize = groups
            .iter()
            .flat_map(|g| g.iter())
            .map(|r| (r.end - r.start) as usize)
            .sum();
        let plan = ScanPlan::new(
            groups.iter().copied(),
            self.resident.chunk_rows,
            &self.resident.caps(),
            self.task_entries(count),
        );
        self.rec.tasks.extend_from_slice(&plan.tasks);
        let lpq = plan.lists_per_query;
        self.rec.lists_hits = nq as u64 * lpq as u64 * k as u64;
        let max_x = self.ctx.limits.max_compute_workgroups_per_dimension;
        for &(chunk, first, n) in &plan.runs {
            let mut t = 0;
            while t < n {
                let x = (n - t).min(max_x);
                let mut q = 0;
                while q < nq as u32 {
                    let y = (nq as u32 - q).min(max_x);
                    let params = self.rec.push_params(&ListParams {
                        task_base: first + t,
                        n_tasks: x,
                        q_base: q,
                        lists_per_query: lpq,
                        k,
                        // ScanParams: `floor` (f32 bits), `prune`, pad.
                        stride: floor.max(f32::MIN).to_bits(),
                        pad: [self.options.prune as u32, 0],
                    });
                    self.rec.ops.push(Op::Scan {
                        chunk,
                        params,
                        x,
                        y,
                    });
                    q += y;
                }
                t += x;
            }
        }
        let merge_groups: Vec<(u32, u32)> = (0..nq as u32)
            .flat_map(|q| plan.groups.iter().map(move |&(f, n)| (q * lpq + f, n)))
            .collect();
        self.plan_merge(&merge_groups, k);
    }

    /// Records the batched path for `nq` queries over `ranges`; result list `q` holds query
    /// `q`'s best `k`.
    fn record_gemm(&mut self, queries: &[f32], nq: usize, ranges: &[Range<u32>], k: u32) {
        self.rec.clear();
        self.push_queries(queries);
        let count: u64 = ranges.iter().map(|r| (r.end - r.start) as u64).sum();
        let score_cap = self
            .options
            .score_matrix_bytes
            .min(self.max_binding())
            .max(4 * 64 * 64);
        let block_cols = count.min(score_cap / 4 / GEMM_TILE as u64).max(1) as u32;
        let qb = ((score_cap / 4 / block_cols as u64) / GEMM_TILE as u64 * GEMM_TILE as u64)
            .clamp(
                GEMM_TILE as u64,
                nq.next_multiple_of(GEMM_TILE as usize) as u64,
            )
            .min(65_535 / GEMM_TILE as u64 * GEMM_TILE as u64) as u32;
        let plan = GemmPlan::new(ranges, self.resident.chunk_rows, block_cols, 4096);
        let lpq = plan.lists_per_query;
        self.rec.lists_hits = nq as u64 * lpq as u64 * k as u64;
        let mut task_bases = Vec::with_capacity(plan.blocks.len());
        for b in &plan.blocks {
            task_bases.push(self.rec.tasks.len() as u32);
            self.rec.tasks.extend_from_slice(&b.tasks);
        }
        self.rec.scores_bytes = qb as u64 * block_cols as u64 * 4;
        let max_x = self.ctx.limits.max_compute_workgroups_per_dimension;
        let caps = self.resident.caps();
        let mut merge_groups = Vec::with_capacity(nq);
        let mut q0 = 0u32;
        while q0 < nq as u32 {
            let n_q = (nq as u32 - q0).min(qb);
            for (b, block) in plan.blocks.iter().enumerate() {
                for item in &block.items {
                    let p = item.piece;
                    let params = self.rec.push_params(&GemmParams {
                        row_start: p.row_start,
                        n_rows: p.rows(),
                        cap: caps[p.chunk as usize],
                        q_base: q0,
                        n_q,
                        col_base: item.col_base,
                        stride: block_cols,
                        pad: 0,
                    });
                    self.rec.ops.push(Op::Gemm {
                        chunk: p.chunk,
                        params,
                        x: p.rows().div_ceil(GEMM_TILE),
                        y: n_q.div_ceil(GEMM_TILE),
                    });
                }
                let n_tasks = block.tasks.len() as u32;
                let mut t = 0;
                while t < n_tasks {
                    let x = (n_tasks - t).min(max_x);
                    let params = self.rec.push_params(&ListParams {
                        task_base: task_bases[b] + t,
                        n_tasks: x,
                        q_base: q0,
                        lists_per_query: lpq,
                        k,
                        stride: block_cols,
                        pad: [0; 2],
                    });
                    self.rec.ops.push(Op::Select { params, x, y: n_q });
                    t += x;
                }
            }
            merge_groups.extend((q0..q0 + n_q).map(|q| (q * lpq, lpq)));
            q0 += n_q;
        }
        self.plan_merge(&merge_groups, k);
    }

    /// Binds, submits and reads back the recording; `self.raw` receives the merged lists.
    fn execute(&mut self) -> Result<(), GpuError> {
        let limit = self.max_binding();
        let ctx = &self.ctx;
        let rec = &self.rec;
        let bufs = &mut self.bufs;
        let kernels = &self.kernels;
        let chunks = &self.resident.chunks;
        let raw = &mut self.raw;
        let hit = std::mem::size_of::<RawHit>() as u64;
        ctx.scoped("searching", || {
            let uniform_limit = ctx.limits.max_buffer_size;
            let params = bufs
                .params
                .get(ctx, rec.params.len() as u64, uniform_limit)?
                .clone();
            let queries = bufs
                .queries
                .get(ctx, rec.queries.len() as u64 * 4, limit)?
                .clone();
            let tasks = bufs
                .tasks
                .get(ctx, std::mem::size_of_val(&rec.tasks[..]) as u64, limit)?
                .clone();
            let groups = bufs
                .groups
                .get(ctx, std::mem::size_of_val(&rec.groups[..]) as u64, limit)?
                .clone();
            let lists = bufs.lists.get(ctx, rec.lists_hits * hit, limit)?.clone();
            let lists2 = bufs.lists2.get(ctx, rec.lists2_hits * hit, limit)?.clone();
            let merged = bufs.merged.get(ctx, rec.merged_hits * hit, limit)?.clone();
            let scores = bufs.scores.get(ctx, rec.scores_bytes, limit)?.clone();
            let out_bytes = rec.merged_hits * hit;
            let readback = bufs.readback.get(ctx, out_bytes, u64::MAX)?.clone();
            ctx.queue.write_buffer(&params, 0, &rec.params);
            ctx.queue
                .write_buffer(&queries, 0, bytemuck::cast_slice(&rec.queries));
            if !rec.tasks.is_empty() {
                ctx.queue
                    .write_buffer(&tasks, 0, bytemuck::cast_slice(&rec.tasks));
            }
            if !rec.groups.is_empty() {
                ctx.queue
                    .write_buffer(&groups, 0, bytemuck::cast_slice(&rec.groups));
            }

            let params_binding = wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &params,
                offset: 0,
                size: wgpu::BufferSize::new(PARAMS_SIZE),
            });
            let bind = |layout: &wgpu::BindGroupLayout, rest: &[&wgpu::Buffer]| {
                let mut entries = vec![wgpu::BindGroupEntry {
                    binding: 0,
                    resource: params_binding.clone(),
                }];
                for (i, b) in rest.iter().enumerate() {
                    entries.push(wgpu::BindGroupEntry {
                        binding: i as u32 + 1,
                        resource: b.as_entire_binding(),
                    });
                }
                ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: None,
                    layout,
                    entries: &entries,
                })
            };
            let mut scan_groups: Vec<Option<wgpu::BindGroup>> =
                (0..chunks.len()).map(|_| None).collect();
            let mut gemm_groups: Vec<Option<wgpu::BindGroup>> =
                (0..chunks.len()).map(|_| None).collect();
            let mut select_group = None;
            let mut merge_groups: [[Option<wgpu::BindGroup>; 3]; 2] = Default::default();
            let list_buf = |i: u8| match i {
                0 => &lists,
                1 => &lists2,
                _ => &merged,
            };
            // Bind groups first (they must outlive the pass).
            for op in &rec.ops {
                match *op {
                    Op::Scan { chunk, .. } => {
                        let c = chunk as usize;
                        if scan_groups[c].is_none() {
                            scan_groups[c] = Some(bind(
                                &kernels.scan.layout,
                                &[&chunks[c].buffer, &queries, &tasks, &lists],
                            ));
                        }
                    }
                    Op::Gemm { chunk, .. } => {
                        let c = chunk as usize;
                        if gemm_groups[c].is_none() {
                            gemm_groups[c] = Some(bind(
                                &kernels.gemm.layout,
                                &[&chunks[c].buffer, &queries, &scores],
                            ));
                        }
                    }
                    Op::Select { .. } => {
                        if select_group.is_none() {
                            select_group =
                                Some(bind(&kernels.select.layout, &[&scores, &tasks, &lists]));
                        }
                    }
                    Op::Merge { src, dst, .. } => {
                        let slot = &mut merge_groups[src as usize][dst as usize];
                        if slot.is_none() {
                            *slot = Some(bind(
                                &kernels.merge.layout,
                                &[list_buf(src), &groups, list_buf(dst)],
                            ));
                        }
                    }
                }
            }
            let mut encoder = ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("search"),
                });
            {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("search"),
                    timestamp_writes: None,
                });
                let offset = |slot: u32| (slot as u64 * PARAMS_STRIDE) as u32;
                for op in &rec.ops {
                    match *op {
                        Op::Scan {
                            chunk,
                            params,
                            x,
                            y,
                        } => {
                            pass.set_pipeline(&kernels.scan.pipeline);
                            pass.set_bind_group(
                                0,
                                scan_groups[chunk as usize].as_ref(),
                                &[offset(params)],
                            );
                            pass.dispatch_workgroups(x, y, 1);
                        }
                        Op::Gemm {
                            chunk,
                            params,
                            x,
                            y,
                        } => {
                            pass.set_pipeline(&kernels.gemm.pipeline);
                            pass.set_bind_group(
                                0,
                                gemm_groups[chunk as usize].as_ref(),
                                &[offset(params)],
                            );
                            pass.dispatch_workgroups(x, y, 1);
                        }
                        Op::Select { params, x, y } => {
                            pass.set_pipeline(&kernels.select.pipeline);
                            pass.set_bind_group(0, select_group.as_ref(), &[offset(params)]);
                            pass.dispatch_workgroups(x, y, 1);
                        }
                        Op::Merge {
                            params,
                            x,
                            src,
                            dst,
                        } => {
                            pass.set_pipeline(&kernels.merge.pipeline);
                            pass.set_bind_group(
                                0,
                                merge_groups[src as usize][dst as usize].as_ref(),
                                &[offset(params)],
                            );
                            pass.dispatch_workgroups(x, 1, 1);
                        }
                    }
                }
            }
            encoder.copy_buffer_to_buffer(&merged, 0, &readback, 0, out_bytes);
            ctx.queue.submit([encoder.finish()]);
            let (tx, rx) = std::sync::mpsc::channel();
            readback.map_async(wgpu::MapMode::Read, 0..out_bytes, move |r| {
                let _ = tx.send(r);
            });
            ctx.wait()?;
            let mapped = rx
                .try_recv()
                .map_err(|_| GpuError::Failed {
                    context: "reading results back".into(),
                    message: "the map callback did not run".into(),
                })?
                .map_err(|e| GpuError::Failed {
                    context: "reading results back".into(),
                    message: e.to_string(),
                });
            mapped?;
            {
                let view = readback
                    .slice(0..out_bytes)
                    .get_mapped_range()
                    .map_err(|e| GpuError::Failed {
                        context: "reading results back".into(),
                        message: e.to_string(),
                    })?;
                raw.clear();
                raw.extend_from_slice(bytemuck::cast_slice(&view));
            }
            readback.unmap();
            Ok(())
        })
    }

    /// Copies `lists` result lists of `k` from `self.raw` into `out`.
    fn unpack(&self, lists: usize, k: usize, out: &mut Vec<Vec<Hit>>) {
        out.resize_with(lists, Vec::new);
        for (o, list) in out.iter_mut().zip(self.raw.chunks_exact(k)) {
            o.clear();
            o.extend(
                list.iter()
                    .take_while(|h| h.entry != NO_ENTRY)
                    .map(|h| Hit {
                        entry: h.entry,
                        score: h.score,
                    }),
            );
        }
    }

    /// Queries per submission so that the query buffer and candidate lists fit a binding.
    fn queries_per_submit(&self, bytes_per_query: u64) -> usize {
        (self.max_binding() / bytes_per_query.max(1)).max(1) as usize
    }

    fn search(
        &mut self,
        queries: &[f32],
        nq: usize,
        ranges: &[Range<u32>],
        k: usize,
        floor: f32,
        out: &mut Vec<Vec<Hit>>,
    ) -> Result<(), RetrievalError> {
        out.resize_with(nq, Vec::new);
        let count: usize = ranges.iter().map(|r| (r.end - r.start) as usize).sum();
        if k == 0 || count == 0 {
            out.iter_mut().for_each(Vec::clear);
            return Ok(());
        }
        if k > MAX_K {
            return Err(GpuError::KTooLarge { k, max: MAX_K }.into());
        }
        let cd = self.memory.views() * self.memory.dim();
        let qbytes = (self.memory.views() * self.resident.dpad * 4) as u64;
        let gemm = nq >= self.options.gemm_min_queries.max(1);
        let per_query_lists = if gemm {
            (count as u64).div_ceil(4096)
        } else {
            (count as u64).div_ceil(self.task_entries(count) as u64)
        } + (ranges.len() + self.resident.chunks.len()) as u64;
        let per_submit = self
            .queries_per_submit(qbytes)
            .min(self.queries_per_submit(per_query_lists * k as u64 * 8));
        let mut results: Vec<Vec<Hit>> = Vec::new();
        let mut q0 = 0;
        while q0 < nq {
            let n = (nq - q0).min(per_submit);
            let qs = &queries[q0 * cd..(q0 + n) * cd];
            if gemm {
                self.record_gemm(qs, n, ranges, k as u32);
            } else {
                self.record_scan(qs, n, &[ranges], k as u32, floor);
            }
            self.execute()?;
            self.unpack(n, k, &mut results);
            for (o, r) in out[q0..q0 + n].iter_mut().zip(&results) {
                o.clear();
                o.extend_from_slice(r);
            }
            q0 += n;
        }
        Ok(())
    }
}

impl RetrievalBackend for GpuBackend {
    fn max_k(&self) -> usize {
        MAX_K
    }

    fn name(&self) -> String {
        format!(
            "gpu-{}{}-{}",
            self.format,
            if self.ctx.subgroups { "-sg" } else { "" },
            self.ctx.adapter.name
        )
    }

    fn memory(&self) -> &Arc<Memory> {
        &self.memory
    }

    fn top_k(
        &mut self,
        queries: &[f32],
        scope: Scope<'_>,
        k: usize,
        out: &mut Vec<Vec<Hit>>,
    ) -> Result<(), RetrievalError> {
        let all = 0..self.memory.len() as u32;
        let ranges: &[Range<u32>] = match scope {
            Scope::All => std::slice::from_ref(&all),
            Scope::Ranges(r) => r,
        };
        let nq = self.check(queries, ranges)?;
        self.search(queries, nq, ranges, k, f32::NEG_INFINITY, out)
    }

    fn top_k_above(
        &mut self,
        queries: &[f32],
        scope: Scope<'_>,
        k: usize,
        floor: f32,
        out: &mut Vec<Vec<Hit>>,
    ) -> Result<(), RetrievalError> {
        let all = 0..self.memory.len() as u32;
        let ranges: &[Range<u32>] = match scope {
            Scope::All => std::slice::from_ref(&all),
            Scope::Ranges(r) => r,
        };
        let nq = self.check(queries, ranges)?;
        // The batched (gemm) path ignores the floor, as the contract allows.
        let floor = if floor.is_nan() {
            f32::NEG_INFINITY
        } else {
            floor
        };
        self.search(queries, nq, ranges, k, floor, out)
    }

    fn top_k_per_segment(
        &mut self,
        query: &[f32],
        segments: &[Range<u32>],
        k: usize,
        out: &mut Vec<Vec<Hit>>,
    ) -> Result<(), RetrievalError> {
        let nq = self.check(query, segments)?;
        if nq != 1 {
            return Err(RetrievalError::QueryShape {
                found: query.len(),
                expected: self.memory.views() * self.memory.dim(),
            });
        }
        out.resize_with(segments.len(), Vec::new);
        if k == 0 || segments.is_empty() {
            out.iter_mut().for_each(Vec::clear);
            return Ok(());
        }
        if k > MAX_K {
            return Err(GpuError::KTooLarge { k, max: MAX_K }.into());
        }
        let groups: Vec<&[Range<u32>]> = segments.iter().map(std::slice::from_ref).collect();
        self.record_scan(query, 1, &groups, k as u32, f32::NEG_INFINITY);
        self.execute()?;
        let mut results = Vec::new();
        self.unpack(segments.len(), k, &mut results);
        for (o, r) in out.iter_mut().zip(results) {
            *o = r;
        }
        Ok(())
    }

    fn sync(&mut self, memory: Arc<Memory>) -> Result<(), RetrievalError> {
        let old = &self.memory;
        if memory.views() != old.views()
            || memory.dim() != old.dim()
            || memory.dtype() != old.dtype()
            || memory.len() < old.len()
        {
            return Err(GpuError::NotAnExtension(format!(
                "{} entries of {} x {} {} after {} entries of {} x {} {}",
                memory.len(),
                memory.views(),
                memory.dim(),
                memory.dtype(),
                old.len(),
                old.views(),
                old.dim(),
                old.dtype()
            ))
            .into());
        }
        self.ctx.check().map_err(RetrievalError::from)?;
        self.resident.extend(&self.ctx, &memory)?;
        self.memory = memory;
        Ok(())
    }
}

#[cfg(test)]
mod tests;
