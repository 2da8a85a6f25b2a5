// Row loader for f32 storage. Prepended to kernels that read memory rows (scan, gemm).
//
// A chunk binding holds `[C][cap][D_pad]` f32, view-major, each row padded with zeros to a
// multiple of 16 elements. A block is 8 consecutive elements of one row.

struct Block {
    lo: vec4<f32>,
    hi: vec4<f32>,
}

@group(0) @binding(1) var<storage, read> rows: array<vec4<f32>>;

// Block `i` of the bound chunk (in units of 8 elements from the start of the binding).
fn load_block(i: u32) -> Block {
    return Block(rows[2u * i], rows[2u * i + 1u]);
}
