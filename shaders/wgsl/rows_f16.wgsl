// Row loader for f16 storage on adapters with `shader-f16`: the rows are read as native f16
// vectors and widened to f32 before any arithmetic, so sums accumulate in f32.
//
// Same chunk layout as rows_f32.wgsl, with 2-byte elements.
enable f16;

struct Block {
    lo: vec4<f32>,
    hi: vec4<f32>,
}

@group(0) @binding(1) var<storage, read> rows: array<vec4<f16>>;

fn load_block(i: u32) -> Block {
    return Block(vec4<f32>(rows[2u * i]), vec4<f32>(rows[2u * i + 1u]));
}
