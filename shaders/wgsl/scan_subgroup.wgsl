// Scan kernel, subgroup variant (adapters with the `subgroups` feature): the same results as
// scan.wgsl, with the per-entry reduction done by `subgroupAdd` instead of workgroup memory
// and barriers.
//
// Prepended: a row loader (rows_*.wgsl) and topk.wgsl.
//
// Each subgroup scores one entry at a time: its active lanes, ranked by
// `subgroupExclusiveAdd(1)`, stride over the row's blocks by the number of active lanes, so
// the result does not depend on the subgroup size or on how the implementation packs
// invocations into subgroups. A workgroup scores `num_subgroups` entries per iteration; only
// the top-K flush synchronises the workgroup.
//
// No `enable subgroups;`: naga 30 does not parse that directive yet and exposes the subgroup
// builtins whenever the device has `Features::SUBGROUP`.

// 8-element blocks per padded row (`D_pad / 8`).
override BLOCKS: u32;
// `C`.
override VIEWS: u32;

struct ScanParams {
    task_base: u32,
    n_tasks: u32,
    q_base: u32,
    lists_per_query: u32,
    k: u32,
    // Pruning (scan.wgsl): the caller's floor, and whether to prune at all.
    floor: f32,
    prune: u32,
    pad2: u32,
}

// As in scan.wgsl.
struct Task {
    row_start: u32,
    row_end: u32,
    entry_base: u32,
    cap: u32,
    out: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> params: ScanParams;
@group(0) @binding(2) var<storage, read> queries: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> tasks: array<Task>;
@group(0) @binding(4) var<storage, read_write> lists: array<Hit>;

var<workgroup> n_subgroups: u32;

@compute @workgroup_size(256)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(subgroup_id) sg: u32,
    @builtin(num_subgroups) sg_count: u32,
) {
    let task = tasks[params.task_base + wid.x];
    let q = params.q_base + wid.y;
    let k = params.k;
    let rank = subgroupExclusiveAdd(1u);
    let width = subgroupAdd(1u);
    if lid == 0u {
        n_subgroups = sg_count;
    }
    tk_init(lid);
    let per_iteration = workgroupUniformLoad(&n_subgroups);
    let flush_every = max(1u, CAND / per_iteration);
    var iteration = 0u;
    for (var base = task.row_start; base < task.row_end; base += per_iteration) {
        let row = base + sg;
        if row < task.row_end {
            var m = 3.0e38;
            var pruned = false;
            for (var v = 0u; v < VIEWS; v++) {
                // `m` comes from subgroupAdd, so the whole subgroup (one entry) agrees; the
                // k-th best changes only at flushes.
                if params.prune != 0u && (m < params.floor || m < tk_worst.score) {
                    pruned = true;
                    break;
                }
                let rbase = (v * task.cap + row) * BLOCKS;
                let qbase = (q * VIEWS + v) * BLOCKS * 2u;
                var acc = 0.0;
                for (var b = rank; b < BLOCKS; b += width) {
                    let x = load_block(rbase + b);
                    acc += dot(x.lo, queries[qbase + 2u * b]) + dot(x.hi, queries[qbase + 2u * b + 1u]);
                }
                m = min(m, subgroupAdd(acc));
            }
            if rank == 0u && !pruned {
                tk_offer(Hit(m, task.entry_base + row));
            }
        }
        iteration++;
        if iteration % flush_every == 0u {
            tk_flush(lid, k);
        }
    }
    tk_flush(lid, k);
    let out = (q * params.lists_per_query + task.out) * k;
    for (var i = lid; i < k; i += WG) {
        lists[out + i] = tk_slot(i);
    }
}
