// Batched scoring kernel (calibration): a tiled matrix product per view, `Q_v X_v^T`, with
// the elementwise minimum over views fused in, written as a score matrix that the select
// kernel reduces to per-query top-K candidates.
//
// Prepended: a row loader (rows_*.wgsl: `Block`, `load_block`, binding 1).
//
// One workgroup of 16 x 16 threads computes a 64-query x 64-entry tile; each thread a 4 x 4
// register tile. The depth loop steps 16 elements (two blocks) at a time through workgroup
// memory; f16 storage is widened to f32 as it is staged, so products accumulate in f32.

// 8-element blocks per padded row (`D_pad / 8`, even: rows are padded to 16 elements).
override BLOCKS: u32;
// `C`.
override VIEWS: u32;

const TILE: u32 = 64u;

struct GemmParams {
    // First chunk row of the entries this dispatch scores, and how many.
    row_start: u32,
    n_rows: u32,
    // Rows per view region of the bound chunk.
    cap: u32,
    // First query (in the query buffer) and how many.
    q_base: u32,
    n_q: u32,
    // Score matrix column of the first entry, and the matrix row stride.
    col_base: u32,
    stride: u32,
    pad0: u32,
}

@group(0) @binding(0) var<uniform> params: GemmParams;
@group(0) @binding(2) var<storage, read> queries: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> scores: array<f32>;

// Depth-major tiles: element (depth kk, item i) at [kk * 16 + i / 4][i % 4].
var<workgroup> q_tile: array<vec4<f32>, 256>;
var<workgroup> e_tile: array<vec4<f32>, 256>;

@compute @workgroup_size(16, 16)
fn main(
    @builtin(local_invocation_id) local: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
) {
    let e0 = wid.x * TILE;
    let q0 = wid.y * TILE;
    let tx = local.x;
    let ty = local.y;
    let big = vec4<f32>(3.0e38);
    var m0 = big;
    var m1 = big;
    var m2 = big;
    var m3 = big;
    for (var v = 0u; v < VIEWS; v++) {
        var a0 = vec4<f32>(0.0);
        var a1 = vec4<f32>(0.0);
        var a2 = vec4<f32>(0.0);
        var a3 = vec4<f32>(0.0);
        for (var kb = 0u; kb < BLOCKS; kb += 2u) {
            // Entries: 64 rows x 2 blocks, one block per thread of the first half.
            if lid < 128u {
                let r = lid / 2u;
                let half_k = (lid % 2u) * 8u;
                var x = Block(vec4<f32>(0.0), vec4<f32>(0.0));
                if e0 + r < params.n_rows {
                    x = load_block((v * params.cap + params.row_start + e0 + r) * BLOCKS + kb + lid % 2u);
                }
                let slot = r / 4u;
                let c = r % 4u;
                e_tile[(half_k + 0u) * 16u + slot][c] = x.lo.x;
                e_tile[(half_k + 1u) * 16u + slot][c] = x.lo.y;
                e_tile[(half_k + 2u) * 16u + slot][c] = x.lo.z;
                e_tile[(half_k + 3u) * 16u + slot][c] = x.lo.w;
                e_tile[(half_k + 4u) * 16u + slot][c] = x.hi.x;
                e_tile[(half_k + 5u) * 16u + slot][c] = x.hi.y;
                e_tile[(half_k + 6u) * 16u + slot][c] = x.hi.z;
                e_tile[(half_k + 7u) * 16u + slot][c] = x.hi.w;
            }
            // Queries: 64 queries x 16 elements, one vec4 per thread.
            {
                let qq = lid / 4u;
                let part = lid % 4u;
                var y = vec4<f32>(0.0);
                if q0 + qq < params.n_q {
                    y = queries[((params.q_base + q0 + qq) * VIEWS + v) * BLOCKS * 2u + kb * 2u + part];
                }
                let kk = part * 4u;
                let slot = qq / 4u;
                let c = qq % 4u;
                q_tile[(kk + 0u) * 16u + slot][c] = y.x;
                q_tile[(kk + 1u) * 16u + slot][c] = y.y;
                q_tile[(kk + 2u) * 16u + slot][c] = y.z;
                q_tile[(kk + 3u) * 16u + slot][c] = y.w;
            }
            workgroupBarrier();
            for (var kk = 0u; kk < 16u; kk++) {
                let a = q_tile[kk * 16u + ty];
                let b = e_tile[kk * 16u + tx];
                a0 += a.x * b;
                a1 += a.y * b;
                a2 += a.z * b;
                a3 += a.w * b;
            }
            workgroupBarrier();
        }
        m0 = min(m0, a0);
        m1 = min(m1, a1);
        m2 = min(m2, a2);
        m3 = min(m3, a3);
    }
    var rows = array<vec4<f32>, 4>(m0, m1, m2, m3);
    for (var i = 0u; i < 4u; i++) {
        let qi = q0 + ty * 4u + i;
        if qi < params.n_q {
            for (var j = 0u; j < 4u; j++) {
                let ei = e0 + tx * 4u + j;
                if ei < params.n_rows {
                    scores[qi * params.stride + params.col_base + ei] = rows[i][j];
                }
            }
        }
    }
}
