//! WGSL compute kernels for the GPU retrieval backend, one file per kernel under `wgsl/`.
//!
//! This crate holds shader sources only; `engine`'s GPU backend compiles them with wgpu.
//! Keeping them in a crate of their own lets a shader change rebuild just what includes it.
//!
//! WGSL has no include directive, so a kernel is compiled from parts, in this order:
//!
//! | kernel | parts |
//! |---|---|
//! | scan (one query x one task: fused min cross-view cosine + top-K) | a row loader, [`TOPK`], [`SCAN`] or [`SCAN_SUBGROUP`] |
//! | gemm (batched: tiled `Q_v X_v^T`, minimum over views) | a row loader, [`GEMM`] |
//! | select (top-K of score-matrix rows) | [`TOPK`], [`SELECT`] |
//! | merge (task candidate lists -> final top-K per query or segment) | [`TOPK`], [`MERGE`] |
//!
//! The row loaders ([`ROWS_F32`], [`ROWS_F16`], [`ROWS_F16_PACKED`]) read one 8-element block
//! of a stored row as f32, whatever the storage; [`ROWS_F16`] needs the `shader-f16` feature
//! (`enable f16;`), [`ROWS_F16_PACKED`] does not; [`compose`] hoists `enable` directives.

/// Row loader for f32 storage (binding 1: `array<vec4<f32>>`).
pub const ROWS_F32: &str = include_str!("../wgsl/rows_f32.wgsl");
/// Row loader for f16 storage with the `shader-f16` feature (binding 1: `array<vec4<f16>>`).
pub const ROWS_F16: &str = include_str!("../wgsl/rows_f16.wgsl");
/// Row loader for f16 storage without `shader-f16` (binding 1: `array<vec4<u32>>`, two halves
/// per word, decoded with `unpack2x16float`).
pub const ROWS_F16_PACKED: &str = include_str!("../wgsl/rows_f16_packed.wgsl");
/// Workgroup top-K selection by (score descending, entry ascending).
pub const TOPK: &str = include_str!("../wgsl/topk.wgsl");
/// Scan kernel: min cross-view cosine of every entry of a task against one query + top-K.
pub const SCAN: &str = include_str!("../wgsl/scan.wgsl");
/// Scan kernel, subgroup variant: the per-entry reduction by `subgroupAdd` (needs wgpu's
/// `Features::SUBGROUP`).
pub const SCAN_SUBGROUP: &str = include_str!("../wgsl/scan_subgroup.wgsl");
/// Batched kernel: tiled per-view matrix product with the minimum over views fused in.
pub const GEMM: &str = include_str!("../wgsl/gemm.wgsl");
/// Select kernel: top-K of runs of score-matrix rows.
pub const SELECT: &str = include_str!("../wgsl/select.wgsl");
/// Merge kernel: candidate lists to the final top-K of each group.
pub const MERGE: &str = include_str!("../wgsl/merge.wgsl");

/// The largest `k` the device selection supports (`KMAX` in [`TOPK`]).
pub const KMAX: usize = 512;

/// Concatenates kernel parts into one WGSL module source, with every `enable` directive
/// moved to the top (WGSL requires them before any declaration).
pub fn compose(parts: &[&str]) -> String {
    let mut enables = String::new();
    let mut body = String::new();
    for part in parts {
        for line in part.lines() {
            let out = if line.trim_start().starts_with("enable ") {
                &mut enables
            } else {
                &mut body
            };
            out.push_str(line);
            out.push('\n');
        }
    }
    enables + &body
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kmax_matches_the_shader() {
        assert!(TOPK.contains(&format!("const KMAX: u32 = {KMAX}u;")));
    }

    #[test]
    fn compose_hoists_enables() {
        let src = compose(&[TOPK, ROWS_F16, SCAN_SUBGROUP]);
        let mut lines = src.lines();
        assert_eq!(lines.next(), Some("enable f16;"));
        assert!(!lines.any(|l| l.starts_with("enable ")));
    }

    #[test]
    fn f16_loader_enables_f16_first() {
        let first = ROWS_F16
            .lines()
            .find(|l| !l.trim().is_empty() && !l.trim_start().starts_with("//"));
        assert_eq!(first, Some("enable f16;"));
    }
}
