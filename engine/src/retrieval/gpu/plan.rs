//! Host-side planning: cutting a scope into device work items inside chunks.
//!
//! The device holds the memory in chunks of `chunk_rows` consecutive entries (one buffer and
//! one storage binding each, see `resident.rs`). A kernel dispatch binds one chunk, so every
//! work item lies inside one chunk: the scan kernel's tasks (at most `task_entries` rows),
//! the gemm kernel's pieces and the select kernel's column runs.

use std::ops::Range;

use bytemuck::{Pod, Zeroable};

/// A run of rows of one chunk, as the scan and select kernels read it (`Task` in the WGSL).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
pub(crate) struct Task {
    /// First row (scan: chunk row; select: score-matrix column).
    pub row_start: u32,
    /// One past the last row.
    pub row_end: u32,
    /// Entry of row 0 (wrapping: row `r` is entry `entry_base + r`).
    pub entry_base: u32,
    /// Rows per view region of the chunk (scan only).
    pub cap: u32,
    /// Candidate list of this task, counted per query.
    pub out: u32,
    /// Padding to 32 bytes.
    pub pad: [u32; 3],
}

/// Candidate lists that merge into one result list (`Group` in the WGSL).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
pub(crate) struct GroupDesc {
    /// First list.
    pub list_start: u32,
    /// Number of lists.
    pub n_lists: u32,
    /// Output list.
    pub out: u32,
    /// Padding.
    pub pad: u32,
}

/// A run of consecutive entries inside one chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Piece {
    /// Chunk index.
    pub chunk: u32,
    /// First chunk row.
    pub row_start: u32,
    /// One past the last chunk row.
    pub row_end: u32,
    /// Entry of chunk row 0.
    pub first_entry: u32,
}

impl Piece {
    pub fn rows(&self) -> u32 {
        self.row_end - self.row_start
    }
}

/// Cuts an entry range at chunk boundaries.
pub(crate) fn pieces_of(range: Range<u32>, chunk_rows: u32, out: &mut Vec<Piece>) {
    let mut e = range.start;
    while e < range.end {
        let chunk = e / chunk_rows;
        let first = chunk * chunk_rows;
        let end = range.end.min(first.saturating_add(chunk_rows));
        out.push(Piece {
            chunk,
            row_start: e - first,
            row_end: end - first,
            first_entry: first,
        });
        e = end;
    }
}

/// The scan kernel's work for one query: tasks grouped in dispatch runs by chunk.
#[derive(Debug, Default)]
pub(crate) struct ScanPlan {
    /// Tasks, sorted by chunk (stable); `out` keeps the group-contiguous list order.
    pub tasks: Vec<Task>,
    /// `(chunk, first task, tasks)`: one dispatch each.
    pub runs: Vec<(u32, u32, u32)>,
    /// Candidate lists per query (= tasks).
    pub lists_per_query: u32,
    /// `(first list, lists)` of each result group, in group order.
    pub groups: Vec<(u32, u32)>,
}

impl ScanPlan {
    /// Plans `groups` (each a set of entry ranges) over chunks of `chunk_rows` entries whose
    /// row capacities are `caps`, in tasks of at most `task_entries` rows.
    pub fn new<'a>(
        groups: impl Iterator<Item = &'a [Range<u32>]>,
        chunk_rows: u32,
        caps: &[u32],
        task_entries: u32,
    ) -> Self {
        let mut plan = ScanPlan::default();
        let mut pieces = Vec::new();
        for ranges in groups {
            let first = plan.tasks.len() as u32;
            for r in ranges {
                pieces.clear();
                pieces_of(r.clone(), chunk_rows, &mut pieces);
                for p in &pieces {
                    let mut s = p.row_start;
                    while s < p.row_end {
                        let e = p.row_end.min(s.saturating_add(task_entries));
                        let out = plan.tasks.len() as u32;
                        plan.tasks.push(Task {
                            row_start: s,
                            row_end: e,
                            entry_base: p.first_entry,
                            cap: caps[p.chunk as usize],
                            out,
                            pad: [p.chunk, 0, 0],
                        });
                        s = e;
                    }
                }
            }
            plan.groups.push((first, plan.tasks.len() as u32 - first));
        }
        plan.lists_per_query = plan.tasks.len() as u32;
        // The chunk rides in `pad[0]` until the sort; the kernel ignores padding.
        plan.tasks.sort_by_key(|t| t.pad[0]);
        let mut i = 0;
        while i < plan.tasks.len() {
            let chunk = plan.tasks[i].pad[0];
            let start = i;
            while i < plan.tasks.len() && plan.tasks[i].pad[0] == chunk {
                i += 1;
            }
            plan.runs.push((chunk, start as u32, (i - start) as u32));
        }
        plan
    }
}

/// One gemm dispatch: a piece scored into columns `col_base ..` of the score matrix.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct GemmItem {
    /// The rows.
    pub piece: Piece,
    /// Score-matrix column of `piece.row_start`.
    pub col_base: u32,
}

/// One block of score-matrix columns: what the gemm kernel writes and the select kernel reads.
#[derive(Debug, Default)]
pub(crate) struct ColumnBlock {
    /// Columns used.
    pub cols: u32,
    /// Gemm dispatches.
    pub items: Vec<GemmItem>,
    /// Select tasks (columns of this block; `out` counts over all blocks).
    pub tasks: Vec<Task>,
}

/// The batched path's work: column blocks over the scope, and the lists per query.
#[derive(Debug, Default)]
pub(crate) struct GemmPlan {
    /// Column blocks, in entry order.
    pub blocks: Vec<ColumnBlock>,
    /// Select tasks over all blocks = candidate lists per query.
    pub lists_per_query: u32,
}

impl GemmPlan {
    /// Plans `ranges` in column blocks of at most `block_cols` columns, select tasks of at most
    /// `task_entries` columns.
    pub fn new(ranges: &[Range<u32>], chunk_rows: u32, block_cols: u32, task_entries: u32) -> Self {
        let mut pieces = Vec::new();
        for r in ranges {
            pieces_of(r.clone(), chunk_rows, &mut pieces);
        }
        let mut plan = GemmPlan::default();
        let mut block = ColumnBlock::default();
        let mut lists = 0u32;
        for p in pieces {
            let mut s = p.row_start;
            while s < p.row_end {
                if block.cols == block_cols {
                    plan.blocks.push(std::mem::take(&mut block));
                }
                let n = (p.row_end - s).min(block_cols - block.cols);
                let piece = Piece {
                    row_start: s,
                    row_end: s + n,
                    ..p
                };
                block.items.push(GemmItem {
                    piece,
                    col_base: block.cols,
                });
                let mut c = 0;
                while c < n {
                    let e = n.min(c.saturating_add(task_entries));
                    let col = block.cols + c;
                    let entry = p.first_entry + s + c;
                    block.tasks.push(Task {
                        row_start: col,
                        row_end: block.cols + e,
                        entry_base: entry.wrapping_sub(col),
                        cap: 0,
                        out: lists,
                        pad: [0; 3],
                    });
                    lists += 1;
                    c = e;
                }
                block.cols += n;
                s += n;
            }
        }
        if block.cols > 0 {
            plan.blocks.push(block);
        }
        plan.lists_per_query = lists;
        plan
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pieces_cut_at_chunk_boundaries() {
        let mut out = Vec::new();
        pieces_of(5..23, 8, &mut out);
        let got: Vec<(u32, u32, u32, u32)> = out
            .iter()
            .map(|p| (p.chunk, p.row_start, p.row_end, p.first_entry))
            .collect();
        assert_eq!(got, vec![(0, 5, 8, 0), (1, 0, 8, 8), (2, 0, 7, 16)]);
    }

    #[test]
    fn scan_plan_covers_every_entry_once_and_runs_by_chunk() {
        let g0 = [0u32..10, 12..30];
        let one = 25u32..26;
        let g1 = [one];
        let g2: [Range<u32>; 0] = [];
        let groups: Vec<&[Range<u32>]> = vec![&g0, &g1, &g2];
        let plan = ScanPlan::new(groups.into_iter(), 8, &[8, 8, 8, 8], 3);
        assert_eq!(plan.groups.len(), 3);
        assert_eq!(plan.groups[2], (plan.lists_per_query, 0));
        // Every entry of each group appears in exactly one of its tasks.
        for (g, ranges) in [&g0[..], &g1[..]].iter().enumerate() {
            let (first, n) = plan.groups[g];
            let mut seen: Vec<u32> = plan
                .tasks
                .iter()
                .filter(|t| t.out >= first && t.out < first + n)
                .flat_map(|t| (t.row_start..t.row_end).map(move |r| t.entry_base + r))
                .collect();
            seen.sort();
            let want: Vec<u32> = ranges.iter().flat_map(|r| r.clone()).collect();
            assert_eq!(seen, want);
        }
        for t in &plan.tasks {
            assert!(t.row_end - t.row_start <= 3 && t.row_end <= 8);
        }
        // Runs are contiguous, one chunk each, ascending.
        let mut next = 0;
        let mut last_chunk = None;
        for &(chunk, start, n) in &plan.runs {
            assert_eq!(start, next);
            assert!(last_chunk < Some(chunk));
            last_chunk = Some(chunk);
            for t in &plan.tasks[start as usize..(start + n) as usize] {
                assert_eq!(t.entry_base, chunk * 8);
            }
            next += n;
        }
        assert_eq!(next as usize, plan.tasks.len());
    }

    #[test]
    fn gemm_plan_maps_columns_to_entries() {
        let ranges = [3u32..20, 30..33];
        let plan = GemmPlan::new(&ranges, 8, 7, 4);
        let mut entries = Vec::new();
        let mut lists = 0;
        for b in &plan.blocks {
            assert!(b.cols <= 7);
            let mut col = 0;
            for it in &b.items {
                assert_eq!(it.col_base, col);
                assert!(it.piece.row_end <= 8);
                col += it.piece.rows();
            }
            assert_eq!(col, b.cols);
            for t in &b.tasks {
                assert_eq!(t.out, lists);
                lists += 1;
                for c in t.row_start..t.row_end {
                    entries.push(t.entry_base.wrapping_add(c));
                }
            }
        }
        assert_eq!(lists, plan.lists_per_query);
        let want: Vec<u32> = ranges.iter().flat_map(|r| r.clone()).collect();
        assert_eq!(entries, want);
    }
}
