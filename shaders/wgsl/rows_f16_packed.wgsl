// Row loader for f16 storage on adapters without `shader-f16`: each u32 holds two f16 values
// (little-endian, element 2j in the low half), decoded with the core builtin
// `unpack2x16float`. Same chunk layout and results as rows_f16.wgsl.

struct Block {
    lo: vec4<f32>,
    hi: vec4<f32>,
}

@group(0) @binding(1) var<storage, read> rows: array<vec4<u32>>;

fn load_block(i: u32) -> Block {
    let w = rows[i];
    return Block(
        vec4<f32>(unpack2x16float(w.x), unpack2x16float(w.y)),
        vec4<f32>(unpack2x16float(w.z), unpack2x16float(w.w)),
    );
}
