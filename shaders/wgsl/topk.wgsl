// Workgroup top-K selection, shared by the scan, select and merge kernels (prepended to them).
//
// Order of the SPEC (section 3.2): larger score first, ties to the smaller entry index. The
// workgroup keeps its `k` best hits sorted in `tk_best`; any thread may offer a hit with
// `tk_offer`, which appends it to `tk_cand` when it beats the current k-th best (one compare:
// after warm-up almost every offer is rejected there). `tk_flush`, called by the whole
// workgroup in uniform control flow, ranks the union of `tk_best` and `tk_cand` and keeps the
// first `k`. The caller bounds the offers between flushes by `CAND`.

const WG: u32 = 256u;
// Largest k the device selection supports (the host checks it).
const KMAX: u32 = 512u;
// Candidate buffer: offers between two flushes.
const CAND: u32 = 256u;
// Union elements per thread during a flush: (KMAX + CAND) / WG.
const PER_THREAD: u32 = 3u;
// Entry index of an empty slot.
const NO_ENTRY: u32 = 0xffffffffu;
// Score of an empty slot: below every finite score (a WGSL constant may not be infinite).
const LOWEST: f32 = -3.0e38;

struct Hit {
    score: f32,
    entry: u32,
}

var<workgroup> tk_best: array<Hit, KMAX>;
var<workgroup> tk_cand: array<Hit, CAND>;
var<workgroup> tk_n_cand: atomic<u32>;
var<workgroup> tk_n_best: u32;
var<workgroup> tk_worst: Hit;
var<workgroup> tk_count: u32;

fn tk_better(a: Hit, b: Hit) -> bool {
    return a.score > b.score || (a.score == b.score && a.entry < b.entry);
}

fn tk_init(lid: u32) {
    if lid == 0u {
        tk_n_best = 0u;
        atomicStore(&tk_n_cand, 0u);
        tk_worst = Hit(LOWEST, NO_ENTRY);
    }
    workgroupBarrier();
}

// Offers a hit; any thread, any control flow. A NaN score is never admitted.
fn tk_offer(h: Hit) {
    if tk_better(h, tk_worst) {
        let i = atomicAdd(&tk_n_cand, 1u);
        tk_cand[i] = h;
    }
}

// Number of hits in the sorted `tk_best[0..nb)` that are better than `h` (binary search).
fn tk_rank_in_best(h: Hit, nb: u32) -> u32 {
    var lo = 0u;
    var hi = nb;
    while lo < hi {
        let mid = (lo + hi) / 2u;
        if tk_better(tk_best[mid], h) {
            lo = mid + 1u;
        } else {
            hi = mid;
        }
    }
    return lo;
}

fn tk_rank_in_cand(h: Hit, nc: u32) -> u32 {
    var r = 0u;
    for (var j = 0u; j < nc; j++) {
        if tk_better(tk_cand[j], h) {
            r++;
        }
    }
    return r;
}

// Merges the candidates into the best `k` (whole workgroup, uniform control flow).
fn tk_flush(lid: u32, k: u32) {
    workgroupBarrier();
    if lid == 0u {
        tk_count = atomicLoad(&tk_n_cand);
    }
    let nc = workgroupUniformLoad(&tk_count);
    if nc == 0u {
        return;
    }
    let nb = tk_n_best;
    let total = nb + nc;
    var hits: array<Hit, PER_THREAD>;
    var ranks: array<u32, PER_THREAD>;
    for (var j = 0u; j < PER_THREAD; j++) {
        let i = lid + j * WG;
        ranks[j] = KMAX;
        if i < nb {
            // Already sorted among themselves: its index plus the candidates ahead of it.
            hits[j] = tk_best[i];
            ranks[j] = i + tk_rank_in_cand(hits[j], nc);
        } else if i < total {
            hits[j] = tk_cand[i - nb];
            ranks[j] = tk_rank_in_best(hits[j], nb) + tk_rank_in_cand(hits[j], nc);
        }
    }
    workgroupBarrier();
    for (var j = 0u; j < PER_THREAD; j++) {
        if ranks[j] < k {
            tk_best[ranks[j]] = hits[j];
        }
    }
    workgroupBarrier();
    if lid == 0u {
        let n = min(total, k);
        tk_n_best = n;
        atomicStore(&tk_n_cand, 0u);
        if n == k {
            tk_worst = tk_best[k - 1u];
        }
    }
    workgroupBarrier();
}

// Slot `i` of the final selection (an empty slot past the number of hits found).
fn tk_slot(i: u32) -> Hit {
    if i < tk_n_best {
        return tk_best[i];
    }
    return Hit(LOWEST, NO_ENTRY);
}
