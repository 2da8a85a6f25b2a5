//! Compute pipelines built from the `shaders` crate's WGSL parts.

use std::borrow::Cow;

use super::device::Context;
use super::GpuError;

/// How the kernels read stored rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RowFormat {
    /// f32 storage.
    F32,
    /// f16 storage read as native f16 (`shader-f16`).
    F16,
    /// f16 storage read as packed u32 pairs (no `shader-f16` needed).
    F16Packed,
}

impl RowFormat {
    fn loader(self) -> &'static str {
        match self {
            RowFormat::F32 => shaders::ROWS_F32,
            RowFormat::F16 => shaders::ROWS_F16,
            RowFormat::F16Packed => shaders::ROWS_F16_PACKED,
        }
    }
}

impl std::fmt::Display for RowFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            RowFormat::F32 => "f32",
            RowFormat::F16 => "f16",
            RowFormat::F16Packed => "f16-packed",
        })
    }
}

/// One kernel: its pipeline and bind group layout.
pub(crate) struct Kernel {
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
}

/// The four kernels of the backend, compiled for one memory's shape and storage.
pub(crate) struct Kernels {
    pub scan: Kernel,
    pub gemm: Kernel,
    pub select: Kernel,
    pub merge: Kernel,
}

/// Binding kinds, in binding order.
#[derive(Clone, Copy)]
enum B {
    Params,
    Read,
    Write,
}

impl Kernels {
    /// Compiles the kernels; `blocks` = `D_pad / 8`, `lanes` threads per entry in the scan.
    pub fn new(
        ctx: &Context,
        format: RowFormat,
        blocks: u32,
        views: u32,
        lanes: u32,
        subgroups: bool,
        trusted: bool,
    ) -> Result<Self, GpuError> {
        ctx.scoped("compiling the retrieval kernels", || {
            let shape = [("BLOCKS", blocks as f64), ("VIEWS", views as f64)];
            let scan_consts = [shape[0], shape[1], ("LANES", lanes as f64)];
            use B::*;
            let scan = if subgroups {
                kernel(
                    ctx,
                    "scan (subgroups)",
                    &[format.loader(), shaders::TOPK, shaders::SCAN_SUBGROUP],
                    &[Params, Read, Read, Read, Write],
                    &shape,
                    trusted,
                )
            } else {
                kernel(
                    ctx,
                    "scan",
                    &[format.loader(), shaders::TOPK, shaders::SCAN],
                    &[Params, Read, Read, Read, Write],
                    &scan_consts,
                    trusted,
                )
            };
            Ok(Kernels {
                scan,
                gemm: kernel(
                    ctx,
                    "gemm",
                    &[format.loader(), shaders::GEMM],
                    &[Params, Read, Read, Write],
                    &shape,
                    trusted,
                ),
                select: kernel(
                    ctx,
                    "select",
                    &[shaders::TOPK, shaders::SELECT],
                    &[Params, Read, Read, Write],
                    &[],
                    trusted,
                ),
                merge: kernel(
                    ctx,
                    "merge",
                    &[shaders::TOPK, shaders::MERGE],
                    &[Params, Read, Read, Write],
                    &[],
                    trusted,
                ),
            })
        })
    }
}

fn kernel(
    ctx: &Context,
    name: &str,
    parts: &[&str],
    bindings: &[B],
    constants: &[(&str, f64)],
    trusted: bool,
) -> Kernel {
    let device = &ctx.device;
    let source = shaders::compose(parts);
    let desc = wgpu::ShaderModuleDescriptor {
        label: Some(name),
        source: wgpu::ShaderSource::Wgsl(Cow::Owned(source)),
    };
    let module = if trusted {
        // SAFETY: the kernels index only inside their bindings by construction: every index
        // is bounded by a task, tile or list extent that the host planned inside the bound
        // buffer (plan.rs, resident.rs), and every loop has a bound. The test suite compiles
        // the same kernels with runtime checks on (`GpuOptions::trusted_shaders = false`)
        // and runs them over chunk, tile and list edges.
        unsafe { device.create_shader_module_trusted(desc, wgpu::ShaderRuntimeChecks::unchecked()) }
    } else {
        device.create_shader_module(desc)
    };
    let entries: Vec<wgpu::BindGroupLayoutEntry> = bindings
        .iter()
        .enumerate()
        .map(|(i, b)| wgpu::BindGroupLayoutEntry {
            binding: i as u32,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: match b {
                    B::Params => wgpu::BufferBindingType::Uniform,
                    B::Read => wgpu::BufferBindingType::Storage { read_only: true },
                    B::Write => wgpu::BufferBindingType::Storage { read_only: false },
                },
                has_dynamic_offset: matches!(b, B::Params),
                min_binding_size: None,
            },
            count: None,
        })
        .collect();
    let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some(name),
        entries: &entries,
    });
    let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(name),
        bind_group_layouts: &[Some(&layout)],
        immediate_size: 0,
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(name),
        layout: Some(&pipeline_layout),
        module: &module,
        entry_point: Some("main"),
        compilation_options: wgpu::PipelineCompilationOptions {
            constants,
            // Every kernel writes its workgroup memory before reading it.
            zero_initialize_workgroup_memory: false,
        },
        cache: None,
    });
    Kernel { pipeline, layout }
}
