//! The GPU benchmark table (`bench/gpu.sh` runs this): the CPU benchmark's cases on the wgpu
//! backend, the CPU backend beside each, against the card's measured copy bandwidth.
//!
//! `cargo bench -p bench --bench gpu_table -- [--entries 50000,1000000] [--dtypes f16,f32]
//! [--batches 1000x50000,10000x50000] [--repeats 15] [--no-cpu] [--adapter NAME] [--trusted]`

fn main() -> anyhow::Result<()> {
    let options = bench::gpu::GpuBenchOptions::parse(std::env::args().skip(1))?;
    let report = bench::gpu::run(&options)?;
    println!("{report}");
    Ok(())
}
