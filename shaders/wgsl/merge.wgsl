// Merge kernel: combines candidate lists (k hits each, written by the scan or select kernel
// for the tasks of one query and one scope or segment) into that group's final top-K, so
// that only k hits per group cross back to the host.
//
// Prepended: topk.wgsl.

struct MergeParams {
    group_base: u32,
    n_groups: u32,
    k: u32,
    pad0: u32,
}

// Lists `[list_start, list_start + n_lists)` of `lists` merge into list `out` of `merged`.
struct Group {
    list_start: u32,
    n_lists: u32,
    out: u32,
    pad0: u32,
}

@group(0) @binding(0) var<uniform> params: MergeParams;
@group(0) @binding(1) var<storage, read> lists: array<Hit>;
@group(0) @binding(2) var<storage, read> groups: array<Group>;
@group(0) @binding(3) var<storage, read_write> merged: array<Hit>;

@compute @workgroup_size(256)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
) {
    let g = groups[params.group_base + wid.x];
    let k = params.k;
    tk_init(lid);
    let start = g.list_start * k;
    let end = start + g.n_lists * k;
    for (var base = start; base < end; base += WG) {
        let i = base + lid;
        if i < end {
            let h = lists[i];
            if h.entry != NO_ENTRY {
                tk_offer(h);
            }
        }
        tk_flush(lid, k);
    }
    for (var i = lid; i < k; i += WG) {
        merged[g.out * k + i] = tk_slot(i);
    }
}
