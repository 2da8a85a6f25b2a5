//! The visual-action memory and its file (SPEC.md section 2).
//!
//! Entry `m_{i,u} = (E_{i,u}, A_{i,u})` for trajectory `i` and start `u in 0..=T_i - H_r`:
//! the `C` L2-normalised view vectors of step `u` and the actions `u .. u + H_r`. Entries are
//! ordered by `(i, u)`; that order is the tie-break everywhere.
//!
//! # File layout (version 2, little-endian)
//!
//! ```text
//! [0, 4096)            header (`RawHeader`, 144 bytes, then zeros)
//! sigma_offset         sigma: A x f64, the per-dimension population std of the actions
//! actions_offset       actions: every step of every stored trajectory, [rows][A] f32
//! embeddings_offset    for shard s, for view v: block [rows_s][D] (f32 or f16), each 4096-aligned
//! (flag 1 only)        for shard s, for view v: compact block, 4096-aligned: codes
//!                      [rows_s][D64] i8 (D rounded up to 64, zero-padded), then
//!                      [rows_s] `RowBound` (scale f32, error f32, norm f32, code sum i32)
//! meta_offset          JSON: trajectory names, tasks, sources, success; xxh3 of every section
//! ```
//!
//! Version 2 turned version 1's reserved header word into `flags`; bit 0 says the file holds
//! the compact int8 tier ([`crate::compact`]), which is computed from the stored rows. A
//! version 1 file is a version 2 file without the tier and opens as one.
//!
//! Embeddings are view-major in shards of `shard_entries` entries, so one `(shard, view)` block
//! is a contiguous row-major `[rows][D]` array with the same bytes on the host and on a GPU: the
//! GPU backend uploads block slices without repacking. Actions are stored once per trajectory
//! step (not once per entry): entry `(i, u)` reads the `H_r` rows from `u` on.
//!
//! The header carries its own xxh3 and that of the metadata; the metadata carries the xxh3 of
//! every other section. Loading checks the length, every offset and every checksum, so a
//! truncated or corrupted file is an error, never garbage scores.

use std::io::Write as _;
use std::ops::Range;
use std::path::{Path, PathBuf};

use bytemuck::{Pod, Zeroable};
use half::f16;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use xxhash_rust::xxh3::xxh3_64;

use crate::trajectory::{Trajectory, TrajectoryError, TrajectoryMeta};

const MAGIC: [u8; 8] = *b"AIVAMEM\0";
/// The file format version this build reads and writes.
pub const FORMAT_VERSION: u32 = 2;
/// The oldest file format version this build reads.
pub const OLDEST_FORMAT_VERSION: u32 = 1;
/// Header flag: the file holds the compact int8 tier.
const FLAG_COMPACT: u32 = 1;
const HEADER_REGION: u64 = 4096;
const ALIGN: u64 = 4096;
/// Largest `(shard, view)` block, so one block always fits a GPU storage binding (< 2 GiB).
const MAX_BLOCK_BYTES: u64 = 1 << 30;
/// Default entries per shard (2^18, as `reference/retrieval_and_code_anchors.md` 7b suggests).
pub const DEFAULT_SHARD_ENTRIES: u32 = 1 << 18;

/// Embedding storage precision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    /// 32-bit floats: exact with respect to the normalised input.
    F32,
    /// 16-bit floats: half the bytes; per-score error below 1e-3 for unit vectors.
    F16,
}

impl Dtype {
    /// Bytes per stored element.
    pub fn size(self) -> usize {
        match self {
            Dtype::F32 => 4,
            Dtype::F16 => 2,
        }
    }
    fn code(self) -> u32 {
        match self {
            Dtype::F32 => 0,
            Dtype::F16 => 1,
        }
    }
    fn from_code(c: u32) -> Option<Self> {
        match c {
            0 => Some(Dtype::F32),
            1 => Some(Dtype::F16),
            _ => None,
        }
    }
}

impl std::fmt::Display for Dtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Dtype::F32 => "f32",
            Dtype::F16 => "f16",
        })
    }
}

impl std::str::FromStr for Dtype {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Dtype::F32),
            "f16" => Ok(Dtype::F16),
            _ => Err(format!("unknown dtype {s:?}, expected f32 or f16")),
        }
    }
}

/// Errors of building, loading or extending a memory.
#[derive(Debug, thiserror::Error)]
pub enum MemoryError {
    /// A file operation failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The IO error.
        source: std::io::Error,
    },
    /// The file is shorter (or longer) than its header says.
    #[error("{}: file is {found} bytes but its header describes {expected} bytes (truncated or damaged)", path.display())]
    Truncated {
        /// The file.
        path: PathBuf,
        /// Its length.
        found: u64,
        /// What the header says.
        expected: u64,
    },
    /// Not a memory file.
    #[error("{}: not an AutoIntervene memory file (bad magic)", path.display())]
    BadMagic {
        /// The file.
        path: PathBuf,
    },
    /// A memory file of another format version.
    #[error("{}: memory format version {found} is not supported (this build reads version {FORMAT_VERSION})", path.display())]
    UnsupportedVersion {
        /// The file.
        path: PathBuf,
        /// The version in the file.
        found: u32,
    },
    /// A section's checksum does not match its bytes.
    #[error("{}: checksum mismatch in {section}: the file is corrupted", path.display())]
    Checksum {
        /// The file.
        path: PathBuf,
        /// Which section (header, metadata, sigma, actions, block (shard s, view v)).
        section: String,
    },
    /// The header or metadata is self-inconsistent.
    #[error("{}: corrupted memory file: {what}", path.display())]
    Corrupted {
        /// The file.
        path: PathBuf,
        /// What is inconsistent.
        what: String,
    },
    /// A trajectory input was refused.
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    /// The inputs do not make a valid memory.
    #[error("{0}")]
    Invalid(String),
}

/// The fixed header at offset 0.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct RawHeader {
    magic: [u8; 8],
    version: u32,
    dtype: u32,
    views: u32,
    dim: u32,
    chunk_steps: u32,
    action_dim: u32,
    shard_entries: u32,
    /// Version 1: reserved (0). Version 2: bit 0 = the compact tier is present.
    flags: u32,
    n_entries: u64,
    n_trajectories: u64,
    n_action_rows: u64,
    sigma_offset: u64,
    actions_offset: u64,
    embeddings_offset: u64,
    meta_offset: u64,
    meta_len: u64,
    file_len: u64,
    meta_xxh3: u64,
    header_xxh3: u64,
}

const HEADER_SIZE: usize = std::mem::size_of::<RawHeader>();

impl RawHeader {
    fn checksum(&self) -> u64 {
        let mut copy = *self;
        copy.header_xxh3 = 0;
        xxh3_64(bytemuck::bytes_of(&copy))
    }
}

/// The JSON metadata section.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MetaJson {
    created_by: String,
    trajectories: Vec<TrajectoryRecord>,
    checksums: Checksums,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrajectoryRecord {
    name: String,
    steps: u64,
    #[serde(flatten)]
    meta: TrajectoryMeta,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Checksums {
    sigma: String,
    actions: String,
    blocks: Vec<String>,
    /// The compact tier's blocks (absent without the tier).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    compact: Vec<String>,
}

fn hex(x: u64) -> String {
    format!("{x:016x}")
}

fn align_up(x: u64) -> u64 {
    x.div_ceil(ALIGN) * ALIGN
}

fn checked_align_up(x: u64) -> Option<u64> {
    x.div_ceil(ALIGN).checked_mul(ALIGN)
}

/// The end of the data sections for these header sizes, in checked arithmetic (`None` when it
/// does not fit in a u64). Used to check the sizes of a file's header against its length
/// before the layout (one entry per block) is allocated.
#[allow(clippy::too_many_arguments)]
fn checked_data_end(
    dtype: Dtype,
    views: u64,
    dim: u64,
    action_dim: u64,
    shard_entries: u64,
    n_entries: u64,
    n_action_rows: u64,
    compact: bool,
) -> Option<u64> {
    let actions_offset = checked_align_up(HEADER_REGION.checked_add(action_dim.checked_mul(8)?)?)?;
    let actions_bytes = n_action_rows.checked_mul(action_dim)?.checked_mul(4)?;
    let embeddings_offset = checked_align_up(actions_offset.checked_add(actions_bytes)?)?;
    let row_bytes = dim.checked_mul(dtype.size() as u64)?;
    let full = n_entries / shard_entries;
    let rem = n_entries % shard_entries;
    let full_block = checked_align_up(shard_entries.checked_mul(row_bytes)?)?;
    let rem_block = checked_align_up(rem.checked_mul(row_bytes)?)?;
    let per_view = full.checked_mul(full_block)?.checked_add(rem_block)?;
    let end = embeddings_offset.checked_add(views.checked_mul(per_view)?)?;
    if !compact {
        return Some(end);
    }
    let compact_row = (crate::compact::padded_dim(usize::try_from(dim).ok()?) as u64)
        .checked_add(std::mem::size_of::<crate::compact::RowBound>() as u64)?;
    let full_block = checked_align_up(shard_entries.checked_mul(compact_row)?)?;
    let rem_block = checked_align_up(rem.checked_mul(compact_row)?)?;
    let per_view = full.checked_mul(full_block)?.checked_add(rem_block)?;
    end.checked_add(views.checked_mul(per_view)?)
}

/// One stored trajectory: where its entries and action rows are.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryInfo {
    /// File stem of the source trajectory.
    pub name: String,
    /// Task, source and success labels.
    pub meta: TrajectoryMeta,
    /// `T_i`.
    pub steps: u64,
    /// Index of entry `(i, 0)`.
    pub first_entry: u64,
    /// Number of entries, `T_i - H_r + 1`.
    pub entries: u64,
    /// Row of step 0 in the actions section.
    pub first_action_row: u64,
}

impl TrajectoryInfo {
    /// `last_i = T_i - H_r`, the final valid start.
    pub fn last(&self) -> u64 {
        self.entries - 1
    }
    /// The entry indices of this trajectory.
    pub fn entry_range(&self) -> Range<u32> {
        self.first_entry as u32..(self.first_entry + self.entries) as u32
    }
}

/// Sizes and positions of every section, derived from the header fields alone.
#[derive(Debug, Clone, PartialEq)]
struct Layout {
    dtype: Dtype,
    views: usize,
    dim: usize,
    chunk_steps: usize,
    action_dim: usize,
    shard_entries: u64,
    n_entries: u64,
    n_action_rows: u64,
    sigma_offset: u64,
    actions_offset: u64,
    embeddings_offset: u64,
    /// `(offset, rows)` of block `shard * views + view`.
    blocks: Vec<(u64, u64)>,
    /// `(offset, rows)` of the compact block `shard * views + view` (empty without the tier).
    compact_blocks: Vec<(u64, u64)>,
    /// End of the data sections: where the metadata starts.
    data_end: u64,
}

impl Layout {
    #[allow(clippy::too_many_arguments)]
    fn new(
        dtype: Dtype,
        views: usize,
        dim: usize,
        chunk_steps: usize,
        action_dim: usize,
        shard_entries: u64,
        n_entries: u64,
        n_action_rows: u64,
        compact: bool,
    ) -> Self {
        let sigma_offset = HEADER_REGION;
        let actions_offset = align_up(sigma_offset + 8 * action_dim as u64);
        let embeddings_offset = align_up(actions_offset + 4 * n_action_rows * action_dim as u64);
        let row_bytes = (dim * dtype.size()) as u64;
        let n_shards = n_entries.div_ceil(shard_entries);
        let mut blocks = Vec::with_capacity((n_shards as usize) * views);
        let mut offset = embeddings_offset;
        for s in 0..n_shards {
            let rows = shard_entries.min(n_entries - s * shard_entries);
            for _ in 0..views {
                blocks.push((offset, rows));
                offset = align_up(offset + rows * row_bytes);
            }
        }
        let mut compact_blocks = Vec::new();
        if compact {
            let row = (crate::compact::padded_dim(dim)
                + std::mem::size_of::<crate::compact::RowBound>()) as u64;
            for &(_, rows) in &blocks {
                compact_blocks.push((offset, rows));
                offset = align_up(offset + rows * row);
            }
        }
        Layout {
            dtype,
            views,
            dim,
            chunk_steps,
            action_dim,
            shard_entries,
            n_entries,
            n_action_rows,
            sigma_offset,
            actions_offset,
            embeddings_offset,
            blocks,
            compact_blocks,
            data_end: offset,
        }
    }

    /// The codes and the row records of compact block `b`.
    fn compact_bytes(&self, b: usize) -> (Range<usize>, Range<usize>) {
        let (off, rows) = self.compact_blocks[b];
        let codes = rows as usize * crate::compact::padded_dim(self.dim);
        let records = rows as usize * std::mem::size_of::<crate::compact::RowBound>();
        let off = off as usize;
        (off..off + codes, off + codes..off + codes + records)
    }

    /// The whole of compact block `b`.
    fn compact_block_bytes(&self, b: usize) -> Range<usize> {
        let (codes, records) = self.compact_bytes(b);
        codes.start..records.end
    }

    fn row_bytes(&self) -> usize {
        self.dim * self.dtype.size()
    }

    fn block_bytes(&self, b: usize) -> Range<usize> {
        let (off, rows) = self.blocks[b];
        off as usize..(off + rows * self.row_bytes() as u64) as usize
    }

    fn actions_bytes(&self) -> Range<usize> {
        self.actions_offset as usize
            ..(self.actions_offset + 4 * self.n_action_rows * self.action_dim as u64) as usize
    }

    fn sigma_bytes(&self) -> Range<usize> {
        self.sigma_offset as usize..(self.sigma_offset + 8 * self.action_dim as u64) as usize
    }
}

/// Where the bytes of a memory live.
enum Storage {
    /// A memory-mapped file.
    Mapped(memmap2::Mmap),
    /// A heap image with the exact bytes of a file (8-byte aligned).
    Owned(Vec<u64>, usize),
}

impl Storage {
    fn bytes(&self) -> &[u8] {
        match self {
            Storage::Mapped(m) => m,
            Storage::Owned(v, len) => &bytemuck::cast_slice(v)[..*len],
        }
    }
}

/// One `(shard, view)` block of stored, L2-normalised embeddings: `[rows][D]` row-major.
#[derive(Debug, Clone, Copy)]
pub enum ViewRows<'a> {
    /// f32 storage.
    F32(&'a [f32]),
    /// f16 storage.
    F16(&'a [f16]),
}

impl ViewRows<'_> {
    /// The raw bytes of the block (what a GPU backend uploads).
    pub fn bytes(&self) -> &[u8] {
        match self {
            ViewRows::F32(r) => bytemuck::cast_slice(r),
            ViewRows::F16(r) => bytemuck::cast_slice(r),
        }
    }
}

/// One `(shard, view)` block of the compact tier.
#[derive(Debug, Clone, Copy)]
pub struct CompactRows<'a> {
    /// `[rows][width]` codes.
    pub codes: &'a [i8],
    /// Per row: scale, error and norm bounds, code sum.
    pub records: &'a [crate::compact::RowBound],
    /// Codes per row ([`crate::compact::padded_dim`] of `D`).
    pub width: usize,
}

/// Options of a memory build.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BuildOptions {
    /// `H_r`: actions per entry.
    pub chunk_steps: usize,
    /// Embedding storage.
    pub dtype: Dtype,
    /// Entries per shard; `None` picks the default (capped so a block stays under 1 GiB).
    pub shard_entries: Option<u32>,
    /// Also store the compact int8 tier ([`crate::compact`]): one byte per component plus 16
    /// bytes per row and view, scanned first by the CPU backend's pruned search.
    pub compact: bool,
}

/// A summary of a memory (what `memory info` prints).
#[derive(Debug, Clone, Serialize)]
pub struct MemorySummary {
    /// Number of entries.
    pub entries: u64,
    /// Number of stored trajectories.
    pub trajectories: u64,
    /// `C`.
    pub views: usize,
    /// `D`.
    pub dim: usize,
    /// `H_r`.
    pub chunk_steps: usize,
    /// `A`.
    pub action_dim: usize,
    /// Embedding storage.
    pub dtype: Dtype,
    /// Entries per shard.
    pub shard_entries: u64,
    /// Number of shards.
    pub shards: usize,
    /// Bytes of the whole file.
    pub bytes: u64,
    /// Bytes of embeddings (the compact tier included).
    pub embedding_bytes: u64,
    /// Whether the file holds the compact int8 tier.
    pub compact: bool,
    /// Entries per task label (`null` for unlabelled), in first-seen order.
    pub tasks: Vec<(Option<String>, u64)>,
    /// Per-dimension action standard deviation `sigma`.
    pub sigma: Vec<f64>,
}

impl MemorySummary {
    /// The summary as `memory info` prints it: one `name  value` line each, `file` first.
    pub fn text(&self, file: &Path) -> String {
        use std::fmt::Write as _;
        let mut t = String::new();
        let mut line = |name: &str, value: &dyn std::fmt::Display| {
            let _ = writeln!(t, "{name:<14}{value}");
        };
        line("file", &file.display());
        line("entries", &self.entries);
        line("trajectories", &self.trajectories);
        line("views (C)", &self.views);
        line("dim (D)", &self.dim);
        line("chunk (H_r)", &self.chunk_steps);
        line("actions (A)", &self.action_dim);
        line("dtype", &self.dtype);
        line("compact tier", &if self.compact { "int8" } else { "none" });
        line("bytes", &self.bytes);
        line(
            "shards",
            &format!("{} of {} entries", self.shards, self.shard_entries),
        );
        for (task, n) in &self.tasks {
            let task = task.as_deref().unwrap_or("<none>");
            line("task", &format!("{task}: {n} entries"));
        }
        let sigma: Vec<String> = self.sigma.iter().map(|x| format!("{x:.4}")).collect();
        line("sigma", &format!("[{}]", sigma.join(", ")));
        t
    }
}

/// The visual-action memory `M`: immutable once built, memory-mapped when loaded from a file.
///
/// ```
/// use engine::memory::{BuildOptions, Dtype, Memory};
/// use engine::trajectory::{Trajectory, TrajectoryMeta};
/// // One trajectory of 3 steps, 1 view of width 2, 1 action dimension, H_r = 2.
/// let t = Trajectory::from_parts("demo0", TrajectoryMeta::default(), 3, 1, 2, 1,
///     vec![3.0, 4.0, 1.0, 0.0, 0.0, 2.0], Some(vec![0.0, 1.0, 2.0]), None).unwrap();
/// let opts = BuildOptions { chunk_steps: 2, dtype: Dtype::F32, shard_entries: None, compact: false };
/// let m = Memory::build(&[t], opts).unwrap();
/// assert_eq!(m.len(), 2); // u = 0 and u = 1
/// assert_eq!(m.entry_actions(1), &[1.0, 2.0]);
/// let engine::memory::ViewRows::F32(rows) = m.block(0, 0) else { unreachable!() };
/// assert_eq!(rows, &[0.6, 0.8, 1.0, 0.0]); // normalised
/// ```
pub struct Memory {
    storage: Storage,
    layout: Layout,
    trajectories: Vec<TrajectoryInfo>,
    sigma: Vec<f64>,
    path: Option<PathBuf>,
}

impl std::fmt::Debug for Memory {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Memory")
            .field("path", &self.path)
            .field("entries", &self.layout.n_entries)
            .field("trajectories", &self.trajectories.len())
            .field("views", &self.layout.views)
            .field("dim", &self.layout.dim)
            .field("dtype", &self.layout.dtype)
            .finish()
    }
}

/// Shape of one input trajectory as the layout needs it.
struct Planned {
    name: String,
    meta: TrajectoryMeta,
    steps: u64,
}

impl Memory {
    // ----- accessors -------------------------------------------------------------------------

    /// Number of entries `|M|`.
    pub fn len(&self) -> usize {
        self.layout.n_entries as usize
    }
    /// Whether the memory has no entries (never true for a built memory).
    pub fn is_empty(&self) -> bool {
        self.layout.n_entries == 0
    }
    /// `C`.
    pub fn views(&self) -> usize {
        self.layout.views
    }
    /// `D`.
    pub fn dim(&self) -> usize {
        self.layout.dim
    }
    /// `H_r`.
    pub fn chunk_steps(&self) -> usize {
        self.layout.chunk_steps
    }
    /// `A`.
    pub fn action_dim(&self) -> usize {
        self.layout.action_dim
    }
    /// Embedding storage.
    pub fn dtype(&self) -> Dtype {
        self.layout.dtype
    }
    /// Entries per shard (every shard but the last is full).
    pub fn shard_entries(&self) -> usize {
        self.layout.shard_entries as usize
    }
    /// Number of shards.
    pub fn shards(&self) -> usize {
        self.layout.blocks.len() / self.layout.views.max(1)
    }
    /// The entry range of shard `s`.
    pub fn shard_range(&self, s: usize) -> Range<u32> {
        let start = s as u64 * self.layout.shard_entries;
        let rows = self.layout.blocks[s * self.layout.views].1;
        start as u32..(start + rows) as u32
    }
    /// The stored trajectories, in entry order.
    pub fn trajectories(&self) -> &[TrajectoryInfo] {
        &self.trajectories
    }
    /// `sigma`: per-dimension population standard deviation of the stored actions.
    pub fn sigma(&self) -> &[f64] {
        &self.sigma
    }
    /// The file this memory was loaded from, if any.
    pub fn path(&self) -> Option<&Path> {
        self.path.as_deref()
    }
    /// Bytes of the memory image (equal to the file size).
    pub fn byte_len(&self) -> usize {
        self.storage.bytes().len()
    }

    /// Block `(shard, view)`: the normalised embeddings of the shard's entries for one view.
    pub fn block(&self, shard: usize, view: usize) -> ViewRows<'_> {
        let range = self.layout.block_bytes(shard * self.layout.views + view);
        let bytes = &self.storage.bytes()[range];
        match self.layout.dtype {
            Dtype::F32 => ViewRows::F32(bytemuck::cast_slice(bytes)),
            Dtype::F16 => ViewRows::F16(bytemuck::cast_slice(bytes)),
        }
    }

    /// Whether the memory holds the compact int8 tier.
    pub fn has_compact(&self) -> bool {
        !self.layout.compact_blocks.is_empty()
    }

    /// The compact tier of block `(shard, view)`, if the memory holds one: the int8 codes of
    /// its rows (`[rows][padded_dim(D)]`) and their records.
    pub fn compact_block(&self, shard: usize, view: usize) -> Option<CompactRows<'_>> {
        if !self.has_compact() {
            return None;
        }
        let (codes, records) = self.layout.compact_bytes(shard * self.layout.views + view);
        let bytes = self.storage.bytes();
        Some(CompactRows {
            codes: bytemuck::cast_slice(&bytes[codes]),
            records: bytemuck::cast_slice(&bytes[records]),
            width: crate::compact::padded_dim(self.layout.dim),
        })
    }

    /// The stored (normalised) embedding of `entry` for `view`, widened to f64.
    pub fn embedding_f64(&self, entry: u32, view: usize, out: &mut [f64]) {
        let s = entry as usize / self.shard_entries();
        let row = entry as usize % self.shard_entries();
        let d = self.dim();
        match self.block(s, view) {
            ViewRows::F32(r) => {
                for (o, x) in out.iter_mut().zip(&r[row * d..(row + 1) * d]) {
                    *o = *x as f64;
                }
            }
            ViewRows::F16(r) => {
                for (o, x) in out.iter_mut().zip(&r[row * d..(row + 1) * d]) {
                    *o = x.to_f64();
                }
            }
        }
    }

    /// `(trajectory index, u)` of an entry.
    pub fn locate(&self, entry: u32) -> (usize, u64) {
        let e = entry as u64;
        let i = self.trajectories.partition_point(|t| t.first_entry <= e) - 1;
        (i, e - self.trajectories[i].first_entry)
    }

    /// `A_{i,u}`: the `H_r x A` recorded actions of an entry, row-major.
    pub fn entry_actions(&self, entry: u32) -> &[f32] {
        let (i, u) = self.locate(entry);
        let a = self.layout.action_dim;
        let row = (self.trajectories[i].first_action_row + u) as usize;
        let all: &[f32] = bytemuck::cast_slice(&self.storage.bytes()[self.layout.actions_bytes()]);
        &all[row * a..(row + self.layout.chunk_steps) * a]
    }

    /// Every stored action row, `[rows][A]`.
    pub fn all_actions(&self) -> &[f32] {
        bytemuck::cast_slice(&self.storage.bytes()[self.layout.actions_bytes()])
    }

    /// The entry ranges of trajectories whose task label is `task`.
    pub fn task_ranges(&self, task: &str) -> Vec<Range<u32>> {
        self.trajectories
            .iter()
            .filter(|t| t.meta.task.as_deref() == Some(task))
            .map(|t| t.entry_range())
            .collect()
    }

    /// A summary for `memory info`.
    pub fn summary(&self) -> MemorySummary {
        summarise(
            &self.layout,
            &self.trajectories,
            &self.sigma,
            self.byte_len() as u64,
        )
    }

    // ----- building --------------------------------------------------------------------------

    /// Builds a memory in memory from loaded trajectories (trajectories with `T < H_r` are
    /// skipped with a warning).
    pub fn build(trajectories: &[Trajectory], opts: BuildOptions) -> Result<Memory, MemoryError> {
        let shapes = trajectories.iter().map(InputShape::of).collect();
        Self::extend_image(None, trajectories.iter().map(Ok), shapes, opts, None)
            .map(|(m, _)| m.expect("heap build returns the memory"))
    }

    /// Builds a memory in memory from trajectories made one at a time by `make(i)`, so the
    /// inputs never need to be held together (large synthetic memories, converters).
    /// `shapes[i]` must describe what `make(i)` returns.
    pub fn build_lazy(
        shapes: &[PlannedTrajectory],
        make: impl FnMut(usize) -> Trajectory,
        opts: BuildOptions,
    ) -> Result<Memory, MemoryError> {
        let mut make = make;
        let shapes: Vec<InputShape> = shapes
            .iter()
            .map(|p| InputShape {
                steps: p.steps,
                views: p.views,
                dim: p.dim,
                action_dim: p.action_dim,
                name: p.name.clone(),
                meta: p.meta.clone(),
                path: PathBuf::from(&p.name),
            })
            .collect();
        let n = shapes.len();
        Self::extend_image(None, (0..n).map(|i| Ok(make(i))), shapes, opts, None)
            .map(|(m, _)| m.expect("heap build returns the memory"))
    }

    /// Builds a memory file from trajectory files, loading one trajectory at a time; the file
    /// is written to a temporary name beside `out` and renamed, so it is whole or absent.
    /// `progress` is called after each trajectory.
    pub fn build_file(
        paths: &[PathBuf],
        opts: BuildOptions,
        out: &Path,
        progress: &mut dyn FnMut(usize),
    ) -> Result<MemorySummary, MemoryError> {
        let shapes = inspect_all(paths)?;
        let loaded = load_each(paths, progress);
        let (_, summary) = Self::extend_image(None, loaded, shapes, opts, Some(out))?;
        Ok(summary)
    }

    /// A new memory holding this memory's entries followed by those of `extra` (intervention
    /// segments), without re-reading the original trajectories.
    pub fn append(&self, extra: &[Trajectory]) -> Result<Memory, MemoryError> {
        let shapes = extra.iter().map(InputShape::of).collect();
        Self::extend_image(
            Some(self),
            extra.iter().map(Ok),
            shapes,
            self.build_options(),
            None,
        )
        .map(|(m, _)| m.expect("heap build returns the memory"))
    }

    /// Writes this memory followed by the trajectory files `paths` to `out` (which may be this
    /// memory's own file: the new file replaces it atomically).
    pub fn append_file(
        &self,
        paths: &[PathBuf],
        out: &Path,
        progress: &mut dyn FnMut(usize),
    ) -> Result<MemorySummary, MemoryError> {
        let shapes = inspect_all(paths)?;
        let loaded = load_each(paths, progress);
        let (_, summary) =
            Self::extend_image(Some(self), loaded, shapes, self.build_options(), Some(out))?;
        Ok(summary)
    }

    fn build_options(&self) -> BuildOptions {
        BuildOptions {
            chunk_steps: self.chunk_steps(),
            dtype: self.dtype(),
            shard_entries: Some(self.layout.shard_entries as u32),
            compact: self.has_compact(),
        }
    }

    /// Writes the memory image to `path` (temporary name, then rename).
    pub fn save(&self, path: &Path) -> Result<(), MemoryError> {
        let io = |source| MemoryError::Io {
            path: path.to_path_buf(),
            source,
        };
        // Temp + rename; only a regular file is replaced (see `fileio`).
        fileio::write_atomic(path, self.storage.bytes()).map_err(io)
    }

    /// The core of build and append: plans the layout from the input shapes, fills the image
    /// trajectory by trajectory (loading lazily), computes sigma and checksums, and returns the
    /// memory (heap image, `out = None`) or the summary of the file written to `out`.
    fn extend_image<T, I>(
        base: Option<&Memory>,
        extra: I,
        shapes: Vec<InputShape>,
        opts: BuildOptions,
        out: Option<&Path>,
    ) -> Result<(Option<Memory>, MemorySummary), MemoryError>
    where
        T: std::borrow::Borrow<Trajectory>,
        I: Iterator<Item = Result<T, MemoryError>>,
    {
        // Dimensions: from the base memory, else from the first input.
        let (views, dim, action_dim, reference) = match base {
            Some(m) => (
                m.views(),
                m.dim(),
                m.action_dim(),
                format!(
                    "the memory {}",
                    m.path
                        .as_ref()
                        .map(|p| p.display().to_string())
                        .unwrap_or_default()
                ),
            ),
            None => match shapes.first() {
                Some(s) => (s.views, s.dim, s.action_dim, s.path.display().to_string()),
                None => return Err(MemoryError::Invalid("no trajectories given".into())),
            },
        };
        for s in &shapes {
            for (what, found, expected) in [
                ("C", s.views, views),
                ("D", s.dim, dim),
                ("A", s.action_dim, action_dim),
            ] {
                if found != expected {
                    return Err(TrajectoryError {
                        path: s.path.clone(),
                        kind: crate::trajectory::TrajectoryErrorKind::Disagrees {
                            what,
                            found,
                            expected,
                            reference: reference.clone(),
                        },
                    }
                    .into());
                }
            }
        }
        if opts.chunk_steps == 0 {
            return Err(MemoryError::Invalid(
                "H_r (chunk_steps) must be at least 1".into(),
            ));
        }

        // Plan: old trajectories, then the contributing new ones.
        let h = opts.chunk_steps;
        let mut planned: Vec<Planned> = base
            .map(|m| {
                m.trajectories
                    .iter()
                    .map(|t| Planned {
                        name: t.name.clone(),
                        meta: t.meta.clone(),
                        steps: t.steps,
                    })
                    .collect()
            })
            .unwrap_or_default();
        let n_base = planned.len();
        let mut contributes = Vec::with_capacity(shapes.len());
        for s in &shapes {
            let ok = s.steps >= h;
            if !ok {
                tracing::warn!(
                    "{}: T = {} < H_r = {}: contributes no entries",
                    s.path.display(),
                    s.steps,
                    h
                );
            } else {
                planned.push(Planned {
                    name: s.name.clone(),
                    meta: s.meta.clone(),
                    steps: s.steps as u64,
                });
            }
            contributes.push(ok);
        }
        if planned.is_empty() {
            return Err(MemoryError::Invalid(format!(
                "no trajectory has at least H_r = {h} steps, so the memory would have no entries"
            )));
        }
        {
            let mut seen = std::collections::HashSet::new();
            for p in &planned {
                if !seen.insert(p.name.as_str()) {
                    tracing::warn!(
                        "trajectory name {:?} occurs more than once; references name trajectories by file stem",
                        p.name
                    );
                }
            }
        }
        let n_entries: u64 = planned.iter().map(|p| p.steps - h as u64 + 1).sum();
        let n_rows: u64 = planned.iter().map(|p| p.steps).sum();
        if n_entries > u32::MAX as u64 - 1 {
            return Err(MemoryError::Invalid(format!(
                "{n_entries} entries exceed the limit of {} per memory",
                u32::MAX - 1
            )));
        }
        let shard_entries = match opts.shard_entries {
            Some(0) => {
                return Err(MemoryError::Invalid(
                    "shard_entries must be at least 1".into(),
                ))
            }
            Some(s) => s as u64,
            None => {
                let cap = MAX_BLOCK_BYTES / (dim * opts.dtype.size()) as u64;
                (DEFAULT_SHARD_ENTRIES as u64).min(cap.max(1))
            }
        };
        if shard_entries * (dim * opts.dtype.size()) as u64 > MAX_BLOCK_BYTES
            && opts.shard_entries.is_some()
        {
            return Err(MemoryError::Invalid(format!(
                "shard_entries = {shard_entries} makes blocks larger than {MAX_BLOCK_BYTES} bytes"
            )));
        }
        let layout = Layout::new(
            opts.dtype,
            views,
            dim,
            h,
            action_dim,
            shard_entries,
            n_entries,
            n_rows,
            opts.compact,
        );
        if let Some(m) = base {
            if m.layout.shard_entries != shard_entries
                || m.dtype() != opts.dtype
                || m.chunk_steps() != h
            {
                return Err(MemoryError::Invalid(
                    "append must keep dtype, H_r and shard size".into(),
                ));
            }
        }

        // Infos with prefix sums.
        let mut infos = Vec::with_capacity(planned.len());
        let (mut e, mut r) = (0u64, 0u64);
        for p in &planned {
            let entries = p.steps - h as u64 + 1;
            infos.push(TrajectoryInfo {
                name: p.name.clone(),
                meta: p.meta.clone(),
                steps: p.steps,
                first_entry: e,
                entries,
                first_action_row: r,
            });
            e += entries;
            r += p.steps;
        }

        let mut image = Image::create(out, layout.data_end)?;
        {
            let buf = image.bytes_mut();
            if let Some(m) = base {
                copy_base(m, &layout, buf);
            }
            let mut slot = n_base;
            let mut seen = 0;
            for (t, ok) in extra.zip(&contributes) {
                let t = t?;
                let t = t.borrow();
                let s = &shapes[seen];
                seen += 1;
                if (t.steps, t.views, t.dim, t.action_dim)
                    != (s.steps, s.views, s.dim, s.action_dim)
                {
                    return Err(MemoryError::Invalid(format!(
                        "{} changed while the memory was being built",
                        s.path.display()
                    )));
                }
                if *ok {
                    write_trajectory(&layout, &infos[slot], t, buf);
                    slot += 1;
                }
            }
            if seen != shapes.len() {
                return Err(MemoryError::Invalid(
                    "fewer trajectories than planned".into(),
                ));
            }
        }
        let buf = image.bytes_mut();
        if opts.compact {
            write_compact(&layout, buf);
        }
        let sigma = compute_sigma(&layout, buf);
        buf[layout.sigma_bytes()].copy_from_slice(bytemuck::cast_slice(&sigma));
        let checksums = Checksums {
            sigma: hex(xxh3_64(&buf[layout.sigma_bytes()])),
            actions: hex(xxh3_64(&buf[layout.actions_bytes()])),
            blocks: (0..layout.blocks.len())
                .into_par_iter()
                .map(|b| hex(xxh3_64(&buf[layout.block_bytes(b)])))
                .collect(),
            compact: (0..layout.compact_blocks.len())
                .into_par_iter()
                .map(|b| hex(xxh3_64(&buf[layout.compact_block_bytes(b)])))
                .collect(),
        };
        let meta = MetaJson {
            created_by: format!("autointervene {}", env!("CARGO_PKG_VERSION")),
            trajectories: infos
                .iter()
                .map(|t| TrajectoryRecord {
                    name: t.name.clone(),
                    steps: t.steps,
                    meta: t.meta.clone(),
                })
                .collect(),
            checksums,
        };
        let meta_bytes =
            serde_json::to_vec(&meta).map_err(|e| MemoryError::Invalid(e.to_string()))?;
        let mut header = RawHeader {
            magic: MAGIC,
            version: FORMAT_VERSION,
            dtype: opts.dtype.code(),
            views: views as u32,
            dim: dim as u32,
            chunk_steps: h as u32,
            action_dim: action_dim as u32,
            shard_entries: shard_entries as u32,
            flags: if opts.compact { FLAG_COMPACT } else { 0 },
            n_entries,
            n_trajectories: infos.len() as u64,
            n_action_rows: n_rows,
            sigma_offset: layout.sigma_offset,
            actions_offset: layout.actions_offset,
            embeddings_offset: layout.embeddings_offset,
            meta_offset: layout.data_end,
            meta_len: meta_bytes.len() as u64,
            file_len: layout.data_end + meta_bytes.len() as u64,
            meta_xxh3: xxh3_64(&meta_bytes),
            header_xxh3: 0,
        };
        header.header_xxh3 = header.checksum();
        buf[..HEADER_SIZE].copy_from_slice(bytemuck::bytes_of(&header));
        image.finish(&meta_bytes, layout, infos, sigma)
    }

    // ----- loading ---------------------------------------------------------------------------

    /// Opens a memory file: maps it, checks the header, every offset and every checksum.
    pub fn open(path: &Path) -> Result<Memory, MemoryError> {
        let io = |source| MemoryError::Io {
            path: path.to_path_buf(),
            source,
        };
        // A directory, FIFO or device is refused before it is opened (a FIFO would block).
        let file = fileio::open_input(path).map_err(io)?;
        // SAFETY: the map is read-only; memory files are only ever replaced by rename, never
        // written in place, so the mapped bytes do not change under us.
        let map = unsafe { memmap2::MmapOptions::new().populate().map(&file) }.map_err(io)?;
        Self::from_storage(Storage::Mapped(map), Some(path.to_path_buf()), true)
    }

    /// Opens a memory from the bytes of a memory file (copied into an 8-byte aligned image),
    /// with every check of [`Memory::open`]; errors name `<memory>`. For readers of memories
    /// that do not come from a file (and the fuzz targets).
    pub fn from_bytes(bytes: &[u8]) -> Result<Memory, MemoryError> {
        let mut v = vec![0u64; bytes.len().div_ceil(8)];
        bytemuck::cast_slice_mut::<u64, u8>(&mut v)[..bytes.len()].copy_from_slice(bytes);
        Self::from_storage(Storage::Owned(v, bytes.len()), None, true)
    }

    fn from_storage(
        storage: Storage,
        path: Option<PathBuf>,
        verify: bool,
    ) -> Result<Memory, MemoryError> {
        let p = path.clone().unwrap_or_else(|| PathBuf::from("<memory>"));
        let bytes = storage.bytes();
        let corrupted = |what: String| MemoryError::Corrupted {
            path: p.clone(),
            what,
        };
        if bytes.len() < HEADER_SIZE || bytes.len() < 8 || bytes[..8] != MAGIC {
            if bytes.len() >= 8 && bytes[..8] == MAGIC {
                return Err(MemoryError::Truncated {
                    path: p,
                    found: bytes.len() as u64,
                    expected: HEADER_REGION,
                });
            }
            return Err(MemoryError::BadMagic { path: p });
        }
        let header: RawHeader = bytemuck::pod_read_unaligned(&bytes[..HEADER_SIZE]);
        if !(OLDEST_FORMAT_VERSION..=FORMAT_VERSION).contains(&header.version) {
            return Err(MemoryError::UnsupportedVersion {
                path: p,
                found: header.version,
            });
        }
        if header.checksum() != header.header_xxh3 {
            return Err(MemoryError::Checksum {
                path: p,
                section: "header".into(),
            });
        }
        if header.file_len != bytes.len() as u64 {
            return Err(MemoryError::Truncated {
                path: p,
                found: bytes.len() as u64,
                expected: header.file_len,
            });
        }
        let dtype = Dtype::from_code(header.dtype)
            .ok_or_else(|| corrupted(format!("unknown dtype code {}", header.dtype)))?;
        let known_flags = if header.version >= 2 { FLAG_COMPACT } else { 0 };
        if header.flags & !known_flags != 0 {
            return Err(corrupted(format!(
                "unknown header flags {:#x} for format version {}",
                header.flags & !known_flags,
                header.version
            )));
        }
        let compact = header.flags & FLAG_COMPACT != 0;
        if header.views == 0
            || header.dim == 0
            || header.chunk_steps == 0
            || header.action_dim == 0
            || header.shard_entries == 0
        {
            return Err(corrupted("a zero size in the header".into()));
        }
        // Every size is checked against the file's length before anything is allocated from it.
        let file_len = bytes.len() as u64;
        match checked_data_end(
            dtype,
            header.views.into(),
            header.dim.into(),
            header.action_dim.into(),
            header.shard_entries.into(),
            header.n_entries,
            header.n_action_rows,
            compact,
        ) {
            Some(end) if end <= file_len => {}
            need => {
                return Err(corrupted(format!(
                    "the sizes in the header ({} views, D = {}, A = {}, {} entries, {} action \
                     rows) need {} bytes but the file has {file_len}",
                    header.views,
                    header.dim,
                    header.action_dim,
                    header.n_entries,
                    header.n_action_rows,
                    need.map_or_else(|| "more than 2^64".to_string(), |n| n.to_string())
                )))
            }
        }
        // Each trajectory takes at least one entry, and the metadata lists each one.
        if header.n_trajectories > header.n_entries || header.n_trajectories > header.meta_len {
            return Err(corrupted(format!(
                "the header's {} trajectories exceed its {} entries or its {}-byte metadata",
                header.n_trajectories, header.n_entries, header.meta_len
            )));
        }
        let layout = Layout::new(
            dtype,
            header.views as usize,
            header.dim as usize,
            header.chunk_steps as usize,
            header.action_dim as usize,
            header.shard_entries as u64,
            header.n_entries,
            header.n_action_rows,
            compact,
        );
        if layout.sigma_offset != header.sigma_offset
            || layout.actions_offset != header.actions_offset
            || layout.embeddings_offset != header.embeddings_offset
            || layout.data_end != header.meta_offset
            || header.meta_offset.checked_add(header.meta_len) != Some(header.file_len)
        {
            return Err(corrupted(
                "section offsets disagree with the sizes in the header".into(),
            ));
        }
        let meta_bytes = &bytes[header.meta_offset as usize..header.file_len as usize];
        if xxh3_64(meta_bytes) != header.meta_xxh3 {
            return Err(MemoryError::Checksum {
                path: p,
                section: "metadata".into(),
            });
        }
        let meta: MetaJson =
            serde_json::from_slice(meta_bytes).map_err(|e| corrupted(format!("metadata: {e}")))?;
        if meta.trajectories.len() as u64 != header.n_trajectories {
            return Err(corrupted(
                "trajectory count disagrees with the header".into(),
            ));
        }
        if meta.checksums.blocks.len() != layout.blocks.len()
            || meta.checksums.compact.len() != layout.compact_blocks.len()
        {
            return Err(corrupted(
                "block checksum count disagrees with the layout".into(),
            ));
        }
        let h = header.chunk_steps as u64;
        let mut infos = Vec::with_capacity(meta.trajectories.len());
        let (mut e, mut r) = (0u64, 0u64);
        for t in &meta.trajectories {
            if t.steps < h {
                return Err(corrupted(format!(
                    "trajectory {:?} has {} < H_r steps",
                    t.name, t.steps
                )));
            }
            let entries = t.steps - h + 1;
            if t.steps > header.n_action_rows.saturating_sub(r) {
                return Err(corrupted(
                    "entry or action-row totals disagree with the header".into(),
                ));
            }
            infos.push(TrajectoryInfo {
                name: t.name.clone(),
                meta: t.meta.clone(),
                steps: t.steps,
                first_entry: e,
                entries,
                first_action_row: r,
            });
            e += entries;
            r += t.steps;
        }
        if e != header.n_entries || r != header.n_action_rows {
            return Err(corrupted(
                "entry or action-row totals disagree with the header".into(),
            ));
        }
        if verify {
            let check =
                |range: Range<usize>, expected: &str| hex(xxh3_64(&bytes[range])) == expected;
            if !check(layout.sigma_bytes(), &meta.checksums.sigma) {
                return Err(MemoryError::Checksum {
                    path: p,
                    section: "sigma".into(),
                });
            }
            // Actions and blocks in parallel: this is most of the load time of a large memory.
            let mut jobs: Vec<(Range<usize>, &str, String)> = vec![(
                layout.actions_bytes(),
                meta.checksums.actions.as_str(),
                "actions".to_string(),
            )];
            for (b, c) in meta.checksums.blocks.iter().enumerate() {
                jobs.push((
                    layout.block_bytes(b),
                    c.as_str(),
                    format!(
                        "embeddings block (shard {}, view {})",
                        b / layout.views,
                        b % layout.views
                    ),
                ));
            }
            for (b, c) in meta.checksums.compact.iter().enumerate() {
                jobs.push((
                    layout.compact_block_bytes(b),
                    c.as_str(),
                    format!(
                        "compact block (shard {}, view {})",
                        b / layout.views,
                        b % layout.views
                    ),
                ));
            }
            if let Some((_, _, section)) =
                jobs.par_iter().find_first(|(r, c, _)| !check(r.clone(), c))
            {
                return Err(MemoryError::Checksum {
                    path: p,
                    section: section.clone(),
                });
            }
        }
        let sigma: Vec<f64> = bytemuck::pod_collect_to_vec(&bytes[layout.sigma_bytes()]);
        if let Some(i) = sigma.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(corrupted(format!(
                "sigma[{i}] = {} is not a positive number",
                sigma[i]
            )));
        }
        Ok(Memory {
            storage,
            layout,
            trajectories: infos,
            sigma,
            path,
        })
    }
}

/// The sizes of one trajectory that [`Memory::build_lazy`] will be given.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedTrajectory {
    /// Name (file stem).
    pub name: String,
    /// Labels.
    pub meta: TrajectoryMeta,
    /// `T`.
    pub steps: usize,
    /// `C`.
    pub views: usize,
    /// `D`.
    pub dim: usize,
    /// `A`.
    pub action_dim: usize,
}

/// Sizes of one build input, known before its data is read.
struct InputShape {
    steps: usize,
    views: usize,
    dim: usize,
    action_dim: usize,
    name: String,
    meta: TrajectoryMeta,
    path: PathBuf,
}

impl InputShape {
    fn of(t: &Trajectory) -> Self {
        InputShape {
            steps: t.steps,
            views: t.views,
            dim: t.dim,
            action_dim: t.action_dim,
            name: t.name.clone(),
            meta: t.meta.clone(),
            path: t.path.clone(),
        }
    }
}

fn inspect_all(paths: &[PathBuf]) -> Result<Vec<InputShape>, MemoryError> {
    paths
        .iter()
        .map(|p| {
            let (s, meta) = Trajectory::inspect(p, crate::trajectory::Role::Memory)?;
            Ok(InputShape {
                steps: s.steps,
                views: s.views,
                dim: s.dim,
                action_dim: s.action_dim.unwrap_or(0),
                name: p
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                meta,
                path: p.clone(),
            })
        })
        .collect()
}

fn load_each<'a>(
    paths: &'a [PathBuf],
    progress: &'a mut dyn FnMut(usize),
) -> impl Iterator<Item = Result<Trajectory, MemoryError>> + 'a {
    paths.iter().enumerate().map(move |(k, p)| {
        let t = Trajectory::load(p, crate::trajectory::Role::Memory);
        progress(k + 1);
        t.map_err(MemoryError::from)
    })
}

/// The image under construction: a zeroed heap buffer, or a mapped temporary file.
enum Image {
    Heap(Vec<u64>, usize),
    File {
        tmp: fileio::AtomicFile,
        map: memmap2::MmapMut,
        out: PathBuf,
    },
}

impl Image {
    fn create(out: Option<&Path>, len: u64) -> Result<Image, MemoryError> {
        match out {
            None => Ok(Image::Heap(
                vec![0u64; (len as usize).div_ceil(8)],
                len as usize,
            )),
            Some(out) => {
                let out = out.to_path_buf();
                let io = |source| MemoryError::Io {
                    path: out.clone(),
                    source,
                };
                // Temp + rename (see `fileio`): only a regular file is replaced, the temporary
                // is removed on error, SIGINT and SIGTERM, and by the next run after a kill.
                let tmp = fileio::AtomicFile::create(&out).map_err(io)?;
                tmp.file().set_len(len).map_err(io)?;
                // SAFETY: the temporary file is ours alone (created exclusively) and is only
                // accessed through this map until it is unmapped in `finish`.
                let map = unsafe { memmap2::MmapMut::map_mut(tmp.file()) }.map_err(io)?;
                Ok(Image::File { tmp, map, out })
            }
        }
    }

    fn bytes_mut(&mut self) -> &mut [u8] {
        match self {
            Image::Heap(v, len) => &mut bytemuck::cast_slice_mut(v)[..*len],
            Image::File { map, .. } => map,
        }
    }

    fn finish(
        self,
        meta: &[u8],
        layout: Layout,
        infos: Vec<TrajectoryInfo>,
        sigma: Vec<f64>,
    ) -> Result<(Option<Memory>, MemorySummary), MemoryError> {
        match self {
            Image::Heap(mut v, len) => {
                let total = len + meta.len();
                v.resize(total.div_ceil(8), 0);
                bytemuck::cast_slice_mut::<u64, u8>(&mut v)[len..total].copy_from_slice(meta);
                let m = Memory {
                    storage: Storage::Owned(v, total),
                    layout,
                    trajectories: infos,
                    sigma,
                    path: None,
                };
                let s = m.summary();
                Ok((Some(m), s))
            }
            Image::File { mut tmp, map, out } => {
                let io = |source| MemoryError::Io {
                    path: out.clone(),
                    source,
                };
                map.flush().map_err(io)?;
                drop(map);
                use std::io::{Seek, SeekFrom};
                tmp.file_mut()
                    .seek(SeekFrom::Start(layout.data_end))
                    .map_err(io)?;
                tmp.file_mut().write_all(meta).map_err(io)?;
                tmp.commit().map_err(io)?;
                // Summary straight from what was written (reopening would re-hash it all).
                let summary =
                    summarise(&layout, &infos, &sigma, layout.data_end + meta.len() as u64);
                Ok((None, summary))
            }
        }
    }
}

/// What `memory info` reports, from the layout and trajectory table.
fn summarise(
    layout: &Layout,
    infos: &[TrajectoryInfo],
    sigma: &[f64],
    bytes: u64,
) -> MemorySummary {
    let mut tasks: Vec<(Option<String>, u64)> = Vec::new();
    for t in infos {
        match tasks.iter_mut().find(|(k, _)| *k == t.meta.task) {
            Some((_, n)) => *n += t.entries,
            None => tasks.push((t.meta.task.clone(), t.entries)),
        }
    }
    MemorySummary {
        entries: layout.n_entries,
        trajectories: infos.len() as u64,
        views: layout.views,
        dim: layout.dim,
        chunk_steps: layout.chunk_steps,
        action_dim: layout.action_dim,
        dtype: layout.dtype,
        shard_entries: layout.shard_entries,
        shards: layout.blocks.len() / layout.views.max(1),
        bytes,
        embedding_bytes: layout.data_end - layout.embeddings_offset,
        compact: !layout.compact_blocks.is_empty(),
        tasks,
        sigma: sigma.to_vec(),
    }
}

/// Copies the base memory's actions and embedding rows into the same positions of the new image.
fn copy_base(base: &Memory, layout: &Layout, buf: &mut [u8]) {
    let src = base.storage.bytes();
    let old_actions = base.layout.actions_bytes();
    let new_start = layout.actions_offset as usize;
    buf[new_start..new_start + old_actions.len()].copy_from_slice(&src[old_actions]);
    for b in 0..base.layout.blocks.len() {
        let old = base.layout.block_bytes(b);
        let start = layout.blocks[b].0 as usize;
        buf[start..start + old.len()].copy_from_slice(&src[old]);
    }
}

/// Writes one trajectory's normalised entry embeddings and all its action rows.
fn write_trajectory(layout: &Layout, info: &TrajectoryInfo, t: &Trajectory, buf: &mut [u8]) {
    let (c, d, a) = (layout.views, layout.dim, layout.action_dim);
    let actions = t
        .actions
        .as_ref()
        .expect("memory trajectories carry actions");
    let start = layout.actions_offset as usize + info.first_action_row as usize * a * 4;
    buf[start..start + actions.len() * 4].copy_from_slice(bytemuck::cast_slice(actions));
    let row_bytes = layout.row_bytes();
    let mut row64 = vec![0f64; d];
    for u in 0..info.entries as usize {
        let e = info.first_entry as usize + u;
        let shard = e / layout.shard_entries as usize;
        let row = e % layout.shard_entries as usize;
        for v in 0..c {
            let x = &t.embeddings[(u * c + v) * d..(u * c + v + 1) * d];
            let norm = x
                .iter()
                .map(|&y| (y as f64) * (y as f64))
                .sum::<f64>()
                .sqrt();
            for (o, &y) in row64.iter_mut().zip(x) {
                *o = y as f64 / norm;
            }
            let off = layout.blocks[shard * c + v].0 as usize + row * row_bytes;
            let dst = &mut buf[off..off + row_bytes];
            match layout.dtype {
                Dtype::F32 => {
                    for (k, val) in row64.iter().enumerate() {
                        dst[4 * k..4 * k + 4].copy_from_slice(&(*val as f32).to_le_bytes());
                    }
                }
                Dtype::F16 => {
                    for (k, val) in row64.iter().enumerate() {
                        dst[2 * k..2 * k + 2].copy_from_slice(&f16::from_f64(*val).to_le_bytes());
                    }
                }
            }
        }
    }
}

/// Fills the compact tier from the stored rows (block by block, in parallel).
fn write_compact(layout: &Layout, buf: &mut [u8]) {
    let (d, width) = (layout.dim, crate::compact::padded_dim(layout.dim));
    // Each compact block lies after every embeddings block: split there.
    let split = layout
        .compact_blocks
        .first()
        .map_or(buf.len(), |b| b.0 as usize);
    let (rows_part, compact_part) = buf.split_at_mut(split);
    let rows_part = &*rows_part;
    let mut targets: Vec<(usize, &mut [u8])> = Vec::with_capacity(layout.compact_blocks.len());
    let mut rest = compact_part;
    let mut at = split;
    for b in 0..layout.compact_blocks.len() {
        let range = layout.compact_block_bytes(b);
        let (_, tail) = rest.split_at_mut(range.start - at);
        let (block, tail) = tail.split_at_mut(range.len());
        targets.push((b, block));
        rest = tail;
        at = range.end;
    }
    targets.into_par_iter().for_each(|(b, block)| {
        let rows = layout.compact_blocks[b].1 as usize;
        let src = &rows_part[layout.block_bytes(b)];
        let (codes, records) = block.split_at_mut(rows * width);
        let records: &mut [crate::compact::RowBound] = bytemuck::cast_slice_mut(records);
        let mut wide = vec![0f64; d];
        for r in 0..rows {
            match layout.dtype {
                Dtype::F32 => {
                    let x: &[f32] = bytemuck::cast_slice(&src[r * d * 4..(r + 1) * d * 4]);
                    wide.iter_mut().zip(x).for_each(|(w, v)| *w = *v as f64);
                }
                Dtype::F16 => {
                    let x: &[f16] = bytemuck::cast_slice(&src[r * d * 2..(r + 1) * d * 2]);
                    wide.iter_mut().zip(x).for_each(|(w, v)| *w = v.to_f64());
                }
            }
            let c: &mut [i8] = bytemuck::cast_slice_mut(&mut codes[r * width..(r + 1) * width]);
            records[r] = crate::compact::quantize(&wide, c);
        }
    });
}

/// Population standard deviation (ddof = 0) per action dimension over every stored row; a
/// value below 1e-6 becomes 1.0 (SPEC.md section 2).
fn compute_sigma(layout: &Layout, buf: &[u8]) -> Vec<f64> {
    let a = layout.action_dim;
    let actions: &[f32] = bytemuck::cast_slice(&buf[layout.actions_bytes()]);
    let n = layout.n_action_rows as f64;
    let mut mean = vec![0f64; a];
    for row in actions.chunks_exact(a) {
        for (m, x) in mean.iter_mut().zip(row) {
            *m += *x as f64;
        }
    }
    for m in &mut mean {
        *m /= n;
    }
    let mut var = vec![0f64; a];
    for row in actions.chunks_exact(a) {
        for ((v, x), m) in var.iter_mut().zip(row).zip(&mean) {
            let dx = *x as f64 - m;
            *v += dx * dx;
        }
    }
    var.iter()
        .map(|v| {
            let s = (v / n).sqrt();
            if s < 1e-6 {
                1.0
            } else {
                s
            }
        })
        .collect()
}

#[cfg(test)]
mod tests;
