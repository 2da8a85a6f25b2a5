// Scan kernel: minimum cross-view cosine `s_t(m) = min_c dot(e_t^(c), e^(c))` of every entry
// of a task against one query, fused with the workgroup top-K (SPEC section 3, steps 1-2).
//
// Prepended: a row loader (rows_*.wgsl: `Block`, `load_block`, binding 1) and topk.wgsl.
//
// One workgroup per (task, query): `workgroup_id.x` picks the task of this dispatch,
// `workgroup_id.y` the query. A task is a run of rows inside the bound chunk. `LANES`
// consecutive threads score one entry together: lane `l` reads blocks `l, l + LANES, ...` of
// each view row (neighbouring lanes read neighbouring 32-byte blocks, so loads coalesce), and
// the lanes' partial sums meet in workgroup memory. The workgroup's best `k` hits go to
// `lists`, where the merge kernel combines the tasks.
//
// Certified pruning (`params.prune != 0`): view 0 is scored alone first; an entry whose
// running minimum is already below the threshold (the caller's floor, or the workgroup's
// current k-th best once it has k) can never be selected (`s = min_v s_v`), so its other views
// are not read and it is not offered. The barriers stay in uniform control flow: a pruned
// entry's lanes just skip their loads.

// 8-element blocks per padded row (`D_pad / 8`).
override BLOCKS: u32;
// `C`.
override VIEWS: u32;
// Threads per entry: a power of two dividing WG, at most 32.
override LANES: u32 = 32u;

struct ScanParams {
    task_base: u32,
    n_tasks: u32,
    q_base: u32,
    lists_per_query: u32,
    k: u32,
    // Pruning: the caller's floor, and whether to prune at all.
    floor: f32,
    prune: u32,
    pad2: u32,
}

// A run of rows `[row_start, row_end)` of the bound chunk; chunk row `r` is entry
// `entry_base + r`; `cap` rows per view region; results to list `out` of each query.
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

// Partial dot products of up to 4 views at a time, one per thread.
var<workgroup> partial: array<f32, 1024>;
// Per entry of the iteration (thread group): 1 once pruned.
var<workgroup> pruned: array<u32, 256>;

@compute @workgroup_size(256)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
) {
    let task = tasks[params.task_base + wid.x];
    let q = params.q_base + wid.y;
    let k = params.k;
    let groups = WG / LANES;
    let lane = lid % LANES;
    let leader = lid - lane;
    let flush_every = CAND / groups;
    tk_init(lid);
    var iteration = 0u;
    for (var base = task.row_start; base < task.row_end; base += groups) {
        let row = base + lid / LANES;
        let slot = lid / LANES;
        let live = row < task.row_end;
        var m = 3.0e38;
        if lane == 0u {
            pruned[slot] = 0u;
        }
        workgroupBarrier();
        // Pruning scores view 0 alone first; otherwise up to 4 views per pass.
        var v0 = 0u;
        while v0 < VIEWS {
            var nv = min(4u, VIEWS - v0);
            if params.prune != 0u && v0 == 0u {
                nv = 1u;
            }
            let alive = live && pruned[slot] == 0u;
            for (var dv = 0u; dv < nv; dv++) {
                let v = v0 + dv;
                var acc = 0.0;
                if alive {
                    let rbase = (v * task.cap + row) * BLOCKS;
                    let qbase = (q * VIEWS + v) * BLOCKS * 2u;
                    for (var b = lane; b < BLOCKS; b += LANES) {
                        let x = load_block(rbase + b);
                        acc += dot(x.lo, queries[qbase + 2u * b]) + dot(x.hi, queries[qbase + 2u * b + 1u]);
                    }
                }
                partial[dv * WG + lid] = acc;
            }
            workgroupBarrier();
            if lane == 0u && alive {
                for (var dv = 0u; dv < nv; dv++) {
                    var s = 0.0;
                    for (var l = 0u; l < LANES; l++) {
                        s += partial[dv * WG + leader + l];
                    }
                    m = min(m, s);
                }
                if params.prune != 0u && (m < params.floor || (tk_n_best >= k && m < tk_worst.score)) {
                    pruned[slot] = 1u;
                }
            }
            workgroupBarrier();
            v0 += nv;
        }
        if lane == 0u && live && pruned[slot] == 0u {
            tk_offer(Hit(m, task.entry_base + row));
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
