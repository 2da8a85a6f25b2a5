// Select kernel: the best `k` columns of a run of one score-matrix row (written by the gemm
// kernel), per workgroup, into a candidate list for the merge kernel.
//
// Prepended: topk.wgsl.
//
// One workgroup per (task, query): `workgroup_id.x` picks the task, `workgroup_id.y` the
// matrix row. Column `c` of a task is entry `entry_base + c` (wrapping u32 arithmetic).

struct SelectParams {
    task_base: u32,
    n_tasks: u32,
    q_base: u32,
    lists_per_query: u32,
    k: u32,
    stride: u32,
    pad0: u32,
    pad1: u32,
}

// Columns `[row_start, row_end)`; the other fields as in scan.wgsl.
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

@group(0) @binding(0) var<uniform> params: SelectParams;
@group(0) @binding(1) var<storage, read> scores: array<f32>;
@group(0) @binding(2) var<storage, read> tasks: array<Task>;
@group(0) @binding(3) var<storage, read_write> lists: array<Hit>;

@compute @workgroup_size(256)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
) {
    let task = tasks[params.task_base + wid.x];
    let row = wid.y;
    let k = params.k;
    tk_init(lid);
    for (var base = task.row_start; base < task.row_end; base += WG) {
        let col = base + lid;
        if col < task.row_end {
            tk_offer(Hit(scores[row * params.stride + col], task.entry_base + col));
        }
        tk_flush(lid, k);
    }
    let out = ((params.q_base + row) * params.lists_per_query + task.out) * k;
    for (var i = lid; i < k; i += WG) {
        lists[out + i] = tk_slot(i);
    }
}
