//! Adapter choice, device creation and error capture.
//!
//! wgpu reports most failures asynchronously: validation and out-of-memory errors through
//! error scopes (or, outside any scope, an "uncaptured error" handler whose default panics),
//! device loss through a callback. [`Context`] installs a handler and a callback that record
//! what happened, and every backend call checks them, so a failure is returned as an error
//! and never read back as a result.

use std::sync::{Arc, Mutex};

use super::GpuError;

/// What a search for adapters found (for logs and the backend-choice reason).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AdapterSummary {
    /// Adapter name (`NVIDIA H100 80GB HBM3`, `llvmpipe (LLVM 15.0.6, 256 bits)`).
    pub name: String,
    /// Graphics API (`Vulkan`, `Metal`, ...).
    pub backend: String,
    /// Driver name and version.
    pub driver: String,
    /// Whether it is a software rasteriser on the CPU (lavapipe/llvmpipe, WARP, ...).
    pub software: bool,
}

impl AdapterSummary {
    fn of(info: &wgpu::AdapterInfo) -> Self {
        Self {
            name: info.name.clone(),
            backend: format!("{:?}", info.backend),
            driver: format!("{} {}", info.driver, info.driver_info)
                .trim()
                .to_string(),
            software: info.device_type == wgpu::DeviceType::Cpu,
        }
    }
}

impl std::fmt::Display for AdapterSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} ({}{})",
            self.name,
            self.backend,
            if self.software { ", software" } else { "" }
        )
    }
}

fn instance() -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends: wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12,
        ..wgpu::InstanceDescriptor::new_without_display_handle()
    })
}

/// Every adapter wgpu can open on this machine (none is opened).
pub fn list_adapters() -> Vec<AdapterSummary> {
    let instance = instance();
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    adapters
        .iter()
        .map(|a| AdapterSummary::of(&a.get_info()))
        .collect()
}

fn rank(info: &wgpu::AdapterInfo) -> u8 {
    match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

/// Failures recorded by wgpu's callbacks.
#[derive(Debug, Default)]
pub(crate) struct Faults {
    pub lost: Option<String>,
    pub uncaptured: Option<String>,
}

/// An open device and what the backend needs to know about it.
pub(crate) struct Context {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter: AdapterSummary,
    pub limits: wgpu::Limits,
    pub shader_f16: bool,
    pub subgroups: bool,
    pub faults: Arc<Mutex<Faults>>,
}

impl Context {
    /// Opens the best adapter: by name substring when `name` is given, else hardware first
    /// (discrete, integrated, virtual, other), software only when `allow_software`.
    pub fn open(
        name: Option<&str>,
        allow_software: bool,
        want_f16: bool,
        want_subgroups: bool,
    ) -> Result<Self, GpuError> {
        let instance = instance();
        let mut adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        let found: Vec<AdapterSummary> = adapters
            .iter()
            .map(|a| AdapterSummary::of(&a.get_info()))
            .collect();
        adapters.retain(|a| {
            let info = a.get_info();
            let named = name.is_none_or(|n| info.name.to_lowercase().contains(&n.to_lowercase()));
            named && (allow_software || info.device_type != wgpu::DeviceType::Cpu)
        });
        adapters.sort_by_key(|a| rank(&a.get_info()));
        let Some(adapter) = adapters.into_iter().next() else {
            return Err(GpuError::NoAdapter {
                wanted: match (name, allow_software) {
                    (Some(n), _) => format!("adapter named like {n:?}"),
                    (None, false) => "hardware GPU adapter".into(),
                    (None, true) => "GPU adapter".into(),
                },
                found: found.iter().map(|a| a.to_string()).collect(),
            });
        };
        let info = adapter.get_info();
        let summary = AdapterSummary::of(&info);
        let shader_f16 = want_f16 && adapter.features().contains(wgpu::Features::SHADER_F16);
        let subgroups = want_subgroups && adapter.features().contains(wgpu::Features::SUBGROUP);
        let mut features = wgpu::Features::empty();
        features.set(wgpu::Features::SHADER_F16, shader_f16);
        features.set(wgpu::Features::SUBGROUP, subgroups);
        // Everything the adapter offers: chunk sizes follow from these limits.
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("autointervene retrieval"),
            required_features: features,
            required_limits: limits.clone(),
            memory_hints: wgpu::MemoryHints::Performance,
            ..Default::default()
        }))
        .map_err(|e| GpuError::Device {
            adapter: summary.to_string(),
            message: e.to_string(),
        })?;
        let faults = Arc::new(Mutex::new(Faults::default()));
        let f = faults.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            let mut f = f.lock().unwrap_or_else(|p| p.into_inner());
            if f.uncaptured.is_none() {
                f.uncaptured = Some(e.to_string());
            }
        }));
        let f = faults.clone();
        device.set_device_lost_callback(move |reason, message| {
            let mut f = f.lock().unwrap_or_else(|p| p.into_inner());
            f.lost = Some(format!("{reason:?}: {message}"));
        });
        Ok(Self {
            device,
            queue,
            adapter: summary,
            limits,
            shader_f16,
            subgroups,
            faults,
        })
    }

    /// An error if the device was lost or reported an error outside any scope.
    pub fn check(&self) -> Result<(), GpuError> {
        let f = self.faults.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(reason) = &f.lost {
            return Err(GpuError::DeviceLost {
                reason: reason.clone(),
            });
        }
        if let Some(message) = &f.uncaptured {
            return Err(GpuError::Failed {
                context: "an earlier operation".into(),
                message: message.clone(),
            });
        }
        Ok(())
    }

    /// Runs `f` inside out-of-memory and validation error scopes; any error it caused, or a
    /// lost device, is returned instead of its value.
    pub fn scoped<T>(
        &self,
        context: &str,
        f: impl FnOnce() -> Result<T, GpuError>,
    ) -> Result<T, GpuError> {
        self.check()?;
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let internal = self.device.push_error_scope(wgpu::ErrorFilter::Internal);
        let value = f();
        let internal = pollster::block_on(internal.pop());
        let validation = pollster::block_on(validation.pop());
        let oom = pollster::block_on(oom.pop());
        self.check()?;
        if let Some(e) = oom {
            return Err(GpuError::OutOfMemory {
                context: context.to_string(),
                message: e.to_string(),
            });
        }
        if let Some(e) = validation.or(internal) {
            return Err(GpuError::Failed {
                context: context.to_string(),
                message: e.to_string(),
            });
        }
        value
    }

    /// Blocks until the queue is idle.
    pub fn wait(&self) -> Result<(), GpuError> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| GpuError::Failed {
                context: "waiting for the device".into(),
                message: e.to_string(),
            })
    }
}

/// A measured device-to-device copy rate: the bandwidth limit benchmark reports compare the
/// scan kernel against.
#[derive(Debug, Clone)]
pub struct CopyBandwidth {
    /// The adapter measured.
    pub adapter: AdapterSummary,
    /// Bytes per copy.
    pub bytes: u64,
    /// Copies timed.
    pub copies: u32,
    /// Wall time of the timed copies (one submission), seconds.
    pub seconds: f64,
    /// Memory traffic rate, GB/s: each copy reads and writes `bytes` (2 x bytes of traffic).
    pub gbs: f64,
}

/// Times `copies` copies of a `bytes` buffer (clamped to the adapter's buffer limit) on the
/// adapter the backend would pick (`adapter`: a name substring, as [`super::GpuOptions`]).
pub fn copy_bandwidth(
    adapter: Option<&str>,
    bytes: u64,
    copies: u32,
) -> Result<CopyBandwidth, GpuError> {
    let ctx = Context::open(adapter, true, false, false)?;
    let bytes = bytes.min(ctx.limits.max_buffer_size).max(4) / 4 * 4;
    let make = |usage| {
        ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("bandwidth"),
            size: bytes,
            usage,
            mapped_at_creation: false,
        })
    };
    let (src, dst) = ctx.scoped("allocating bandwidth buffers", || {
        Ok((
            make(wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST),
            make(wgpu::BufferUsages::COPY_DST),
        ))
    })?;
    let run = |n: u32| -> Result<f64, GpuError> {
        let mut encoder = ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        for _ in 0..n {
            encoder.copy_buffer_to_buffer(&src, 0, &dst, 0, bytes);
        }
        let t = std::time::Instant::now();
        ctx.queue.submit([encoder.finish()]);
        ctx.wait()?;
        Ok(t.elapsed().as_secs_f64())
    };
    ctx.scoped("copying", || {
        run(1)?;
        let seconds = run(copies.max(1))?;
        Ok(CopyBandwidth {
            adapter: ctx.adapter.clone(),
            bytes,
            copies: copies.max(1),
            seconds,
            gbs: 2.0 * bytes as f64 * copies.max(1) as f64 / seconds / 1e9,
        })
    })
}
