//! The policy package on disk: a directory holding `policy.toml` and the model files it names.
//! See `policy_adapters/README.md` for the format and the export contract.
//!
//! [`PackageConfig::read`] parses and validates everything that can be checked without opening
//! a model (dimensions, statistics, names); [`crate::Policy::load`] then opens the networks,
//! checks their tensors, and runs one probe proposal to check output shapes and finiteness.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::error::{PolicyError, Result};
use crate::network::{Device, RuntimeKind};
use crate::preprocess::{ChannelOrder, Normalization, Resize};
use crate::STATE_DIM;

/// The package format version this build reads.
pub const FORMAT_VERSION: u32 = 1;

/// The file name of the package description inside a package directory.
pub const PACKAGE_FILE: &str = "policy.toml";

/// The longest observation history a package may ask for (Diffusion Policy uses 2).
pub const MAX_OBS_STEPS: usize = 16;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPackage {
    format_version: u32,
    #[serde(default)]
    name: Option<String>,
    head: String,
    #[serde(default)]
    runtime: RawRuntime,
    observation: RawObservation,
    action: RawAction,
    embedding: RawEmbedding,
    networks: BTreeMap<String, RawNetwork>,
    #[serde(default)]
    sampler: toml::Table,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRuntime {
    #[serde(default = "default_runtime")]
    kind: String,
    #[serde(default = "default_device")]
    device: String,
    #[serde(default)]
    threads: usize,
}

impl Default for RawRuntime {
    fn default() -> Self {
        RawRuntime {
            kind: default_runtime(),
            device: default_device(),
            threads: 0,
        }
    }
}

/// The most intra-op threads `runtime.threads` may ask for.
pub const MAX_THREADS: usize = 1024;
/// The most cameras a package may name.
pub const MAX_CAMERAS: usize = 64;
/// The largest image side, in pixels.
pub const MAX_IMAGE_SIDE: usize = 8192;
/// The longest action horizon.
pub const MAX_HORIZON: usize = 4096;
/// The largest action dimension (embeddings may be 16 times wider).
pub const MAX_DIM: usize = 4096;

fn default_runtime() -> String {
    "ort".to_string()
}

fn default_device() -> String {
    "cpu".to_string()
}

fn one() -> usize {
    1
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawObservation {
    cameras: Vec<String>,
    #[serde(default)]
    state_indices: Option<Vec<usize>>,
    #[serde(default = "one")]
    n_obs_steps: usize,
    image: RawImage,
    state_normalization: Normalization,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawImage {
    height: usize,
    width: usize,
    #[serde(default = "default_resize")]
    resize: Resize,
    #[serde(default = "default_order")]
    channel_order: ChannelOrder,
    #[serde(default = "zeros3")]
    mean: Vec<f32>,
    #[serde(default = "ones3")]
    std: Vec<f32>,
}

fn default_resize() -> Resize {
    Resize::Bilinear
}
fn default_order() -> ChannelOrder {
    ChannelOrder::Rgb
}
fn zeros3() -> Vec<f32> {
    vec![0.0; 3]
}
fn ones3() -> Vec<f32> {
    vec![1.0; 3]
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawAction {
    horizon: usize,
    dim: usize,
    normalization: Normalization,
    #[serde(default)]
    offset: usize,
    #[serde(default)]
    steps: Option<usize>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEmbedding {
    dim: usize,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawNetwork {
    #[serde(default)]
    onnx: Option<PathBuf>,
    #[serde(default)]
    torchscript: Option<PathBuf>,
    #[serde(default)]
    inputs: BTreeMap<String, String>,
    #[serde(default)]
    outputs: BTreeMap<String, String>,
}

/// Image preprocessing settings (`[observation.image]`).
#[derive(Clone, Debug, PartialEq)]
pub struct ImageConfig {
    /// Network input height.
    pub height: usize,
    /// Network input width.
    pub width: usize,
    /// How camera images are brought to `height x width`.
    pub resize: Resize,
    /// The channel order the network expects.
    pub channel_order: ChannelOrder,
    /// Per-channel mean on the `[0, 1]` pixel scale, in the network's channel order.
    pub mean: [f32; 3],
    /// Per-channel standard deviation on the `[0, 1]` pixel scale, network channel order.
    pub std: [f32; 3],
}

/// One network of the package (`[networks.NAME]`).
#[derive(Clone, Debug, PartialEq)]
pub struct NetworkConfig {
    /// The ONNX file, resolved against the package directory.
    pub onnx: Option<PathBuf>,
    /// The TorchScript file, resolved against the package directory.
    pub torchscript: Option<PathBuf>,
    /// Role -> model tensor name, for inputs (a role left out uses its own name).
    pub inputs: BTreeMap<String, String>,
    /// Role -> model tensor name, for outputs.
    pub outputs: BTreeMap<String, String>,
}

impl NetworkConfig {
    /// The model file for `runtime`, if the package ships one.
    pub fn file(&self, runtime: RuntimeKind) -> Option<&Path> {
        match runtime {
            RuntimeKind::Ort => self.onnx.as_deref(),
            RuntimeKind::Tch => self.torchscript.as_deref(),
        }
    }
}

/// A validated `policy.toml`.
#[derive(Clone, Debug, PartialEq)]
pub struct PackageConfig {
    /// The package directory.
    pub dir: PathBuf,
    /// The `policy.toml` path, for messages.
    pub file: PathBuf,
    /// Free-form name.
    pub name: Option<String>,
    /// The head (`act`, `diffusion`, `flow_matching`).
    pub head: String,
    /// Runtime to use unless overridden.
    pub runtime: RuntimeKind,
    /// Device to use unless overridden.
    pub device: Device,
    /// Intra-op threads (0: runtime default).
    pub threads: usize,
    /// Camera names, in the order of the observation's images and of the embeddings.
    pub cameras: Vec<String>,
    /// Which of the 28 state dimensions the network consumes, in order.
    pub state_indices: Vec<usize>,
    /// Observations the networks take at once (LeRobot's `n_obs_steps`): the latest and the
    /// `n_obs_steps - 1` before it, oldest first.
    pub obs_steps: usize,
    /// Image preprocessing.
    pub image: ImageConfig,
    /// Normalisation of the selected state dimensions.
    pub state_normalization: Normalization,
    /// The network's chunk length `H`.
    pub horizon: usize,
    /// Action dimension `A`.
    pub action_dim: usize,
    /// Normalisation of actions (undone on the network's output).
    pub action_normalization: Normalization,
    /// First chunk step proposed (Diffusion Policy proposes from `n_obs_steps - 1`).
    pub action_offset: usize,
    /// Number of steps proposed from `action_offset`.
    pub proposed_steps: usize,
    /// Embedding dimension `D` per view.
    pub embedding_dim: usize,
    /// The networks, by name.
    pub networks: BTreeMap<String, NetworkConfig>,
    /// The head's own settings (`[sampler]`), parsed by the head.
    pub sampler: toml::Table,
}

impl PackageConfig {
    /// Reads and validates `DIR/policy.toml` (or `path` itself if it names a `.toml` file).
    pub fn read(path: &Path) -> Result<PackageConfig> {
        let is_file = path.extension().is_some_and(|e| e == "toml") && !path.is_dir();
        let (dir, file) = if !is_file {
            (path.to_path_buf(), path.join(PACKAGE_FILE))
        } else {
            let dir = path
                .parent()
                .map_or_else(|| PathBuf::from("."), Path::to_path_buf);
            (dir, path.to_path_buf())
        };
        // Only a regular file: a FIFO would block, a directory gives an odd OS error.
        let read = |file: &Path| -> std::io::Result<String> {
            let mut text = String::new();
            std::io::Read::read_to_string(&mut fileio::open_input(file)?, &mut text)?;
            Ok(text)
        };
        let text = read(&file).map_err(|source| PolicyError::Io {
            action: "read",
            path: file.clone(),
            source,
        })?;
        Self::parse(&text, &dir, &file)
    }

    /// Parses and validates package text; `dir` resolves model paths, `file` names errors.
    pub fn parse(text: &str, dir: &Path, file: &Path) -> Result<PackageConfig> {
        let raw: RawPackage = toml::from_str(text).map_err(|e| PolicyError::PackageSyntax {
            path: file.to_path_buf(),
            message: fileio::shorten(&e.to_string()),
        })?;
        let bad = |field: &str, reason: String| PolicyError::InvalidField {
            path: file.to_path_buf(),
            field: field.to_string(),
            reason,
        };
        if raw.format_version != FORMAT_VERSION {
            return Err(bad(
                "format_version",
                format!(
                    "is {}, this build reads version {FORMAT_VERSION}",
                    raw.format_version
                ),
            ));
        }
        let runtime = RuntimeKind::parse(&raw.runtime.kind).ok_or_else(|| {
            bad(
                "runtime.kind",
                format!("`{}` is not `ort` or `tch`", raw.runtime.kind),
            )
        })?;
        let device = Device::parse(&raw.runtime.device).ok_or_else(|| {
            bad(
                "runtime.device",
                format!("`{}` is not `cpu`, `cuda` or `cuda:N`", raw.runtime.device),
            )
        })?;

        // Sane upper bounds: values that validate never overflow an allocation (issue 15).
        if raw.runtime.threads > MAX_THREADS {
            return Err(bad(
                "runtime.threads",
                format!("is {}, expected 0..={MAX_THREADS}", raw.runtime.threads),
            ));
        }
        let obs = raw.observation;
        if obs.cameras.len() > MAX_CAMERAS {
            return Err(bad(
                "observation.cameras",
                format!("names {} cameras, at most {MAX_CAMERAS}", obs.cameras.len()),
            ));
        }
        if obs.cameras.is_empty() {
            return Err(bad(
                "observation.cameras",
                "is empty; a policy sees at least one camera".into(),
            ));
        }
        for (i, c) in obs.cameras.iter().enumerate() {
            if obs.cameras[..i].contains(c) {
                return Err(bad("observation.cameras", format!("names `{c}` twice")));
            }
        }
        let state_indices = obs
            .state_indices
            .unwrap_or_else(|| (0..STATE_DIM).collect());
        if state_indices.is_empty() {
            return Err(bad("observation.state_indices", "is empty".into()));
        }
        for (i, &s) in state_indices.iter().enumerate() {
            if s >= STATE_DIM {
                return Err(bad(
                    "observation.state_indices",
                    format!("index {s} is out of range; the state has {STATE_DIM} dimensions"),
                ));
            }
            if state_indices[..i].contains(&s) {
                return Err(bad(
                    "observation.state_indices",
                    format!("index {s} appears twice"),
                ));
            }
        }
        if !(1..=MAX_OBS_STEPS).contains(&obs.n_obs_steps) {
            return Err(bad(
                "observation.n_obs_steps",
                format!("is {}, expected 1..={MAX_OBS_STEPS}", obs.n_obs_steps),
            ));
        }
        obs.state_normalization
            .validate(state_indices.len())
            .map_err(|r| bad("observation.state_normalization", r))?;

        let img = obs.image;
        if img.height == 0 || img.width == 0 {
            return Err(bad(
                "observation.image",
                "height and width must be positive".into(),
            ));
        }
        if img.height > MAX_IMAGE_SIDE || img.width > MAX_IMAGE_SIDE {
            return Err(bad(
                "observation.image",
                format!(
                    "{}x{} exceeds {MAX_IMAGE_SIDE} pixels a side",
                    img.height, img.width
                ),
            ));
        }
        let three = |field: &str, v: &[f32], positive: bool| -> Result<[f32; 3]> {
            let arr: [f32; 3] = v.try_into().map_err(|_| {
                bad(
                    field,
                    format!("has {} values, expected 3 (one per channel)", v.len()),
                )
            })?;
            if let Some(i) = arr
                .iter()
                .position(|x| !x.is_finite() || (positive && *x <= 0.0))
            {
                return Err(bad(
                    field,
                    format!(
                        "[{i}] = {} must be finite{}",
                        arr[i],
                        if positive { " and > 0" } else { "" }
                    ),
                ));
            }
            Ok(arr)
        };
        let image = ImageConfig {
            height: img.height,
            width: img.width,
            resize: img.resize,
            channel_order: img.channel_order,
            mean: three("observation.image.mean", &img.mean, false)?,
            std: three("observation.image.std", &img.std, true)?,
        };

        let act = raw.action;
        if act.horizon == 0 || act.dim == 0 {
            return Err(bad("action", "horizon and dim must be positive".into()));
        }
        if act.horizon > MAX_HORIZON || act.dim > MAX_DIM {
            return Err(bad(
                "action",
                format!(
                    "horizon {} / dim {} exceed {MAX_HORIZON} / {MAX_DIM}",
                    act.horizon, act.dim
                ),
            ));
        }
        act.normalization
            .validate(act.dim)
            .map_err(|r| bad("action.normalization", r))?;
        if act.offset >= act.horizon {
            return Err(bad(
                "action.offset",
                format!("{} must be below the horizon {}", act.offset, act.horizon),
            ));
        }
        let proposed_steps = act.steps.unwrap_or(act.horizon - act.offset);
        if proposed_steps == 0 || act.offset.saturating_add(proposed_steps) > act.horizon {
            return Err(bad(
                "action.steps",
                format!(
                    "{proposed_steps} steps from offset {} do not fit the horizon {}",
                    act.offset, act.horizon
                ),
            ));
        }
        if raw.embedding.dim == 0 || raw.embedding.dim > MAX_DIM * 16 {
            return Err(bad(
                "embedding.dim",
                format!("is {}, expected 1..={}", raw.embedding.dim, MAX_DIM * 16),
            ));
        }

        let mut networks = BTreeMap::new();
        for (name, n) in raw.networks {
            if n.onnx.is_none() && n.torchscript.is_none() {
                return Err(bad(
                    &format!("networks.{name}"),
                    "names no model file; give `onnx = \"...\"` and/or `torchscript = \"...\"`"
                        .into(),
                ));
            }
            networks.insert(
                name,
                NetworkConfig {
                    onnx: n.onnx.map(|p| dir.join(p)),
                    torchscript: n.torchscript.map(|p| dir.join(p)),
                    inputs: n.inputs,
                    outputs: n.outputs,
                },
            );
        }

        Ok(PackageConfig {
            dir: dir.to_path_buf(),
            file: file.to_path_buf(),
            name: raw.name,
            head: raw.head,
            runtime,
            device,
            threads: raw.runtime.threads,
            cameras: obs.cameras,
            state_indices,
            obs_steps: obs.n_obs_steps,
            image,
            state_normalization: obs.state_normalization,
            horizon: act.horizon,
            action_dim: act.dim,
            action_normalization: act.normalization,
            action_offset: act.offset,
            proposed_steps,
            embedding_dim: raw.embedding.dim,
            networks,
            sampler: raw.sampler,
        })
    }

    /// An [`PolicyError::InvalidField`] for this package.
    pub fn invalid(&self, field: &str, reason: impl Into<String>) -> PolicyError {
        PolicyError::InvalidField {
            path: self.file.clone(),
            field: field.to_string(),
            reason: reason.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"format_version = 1
head = "act"

[observation]
cameras = ["top"]
state_indices = [0, 1]

[observation.state_normalization]
mode = "mean_std"
mean = [0.0, 0.0]
std = [1.0, 1.0]

[observation.image]
height = 8
width = 8
resize = "bilinear"
channel_order = "rgb"
mean = [0.5, 0.5, 0.5]
std = [0.5, 0.5, 0.5]

[action]
horizon = 4
dim = 14

[action.normalization]
mode = "min_max"
min = [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0]
max = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]

[embedding]
dim = 16

[networks.policy]
onnx = "policy.onnx"
"#;

    fn parse(text: &str) -> std::result::Result<PackageConfig, String> {
        PackageConfig::parse(text, Path::new("/pkg"), Path::new("/pkg/policy.toml"))
            .map_err(|e| e.to_string())
    }

    #[test]
    fn absurd_values_are_refused_naming_the_file_and_field() {
        parse(MINIMAL).unwrap();
        for (edit, field) in [
            ("[runtime]\nthreads = 1000000000\n", "runtime.threads"),
            (
                "[runtime]\nthreads = 18446744073709551615\n",
                "runtime.threads",
            ),
        ] {
            let e = parse(&format!("{MINIMAL}{edit}")).unwrap_err();
            assert!(e.contains("policy.toml") && e.contains(field), "{e}");
        }
        for (from, to, field) in [
            ("height = 8", "height = 100000000", "observation.image"),
            ("horizon = 4", "horizon = 4294967296", "action"),
            ("dim = 14", "dim = 9223372036854775807", "action"),
            ("dim = 16", "dim = 4294967296", "embedding.dim"),
        ] {
            let e = parse(&MINIMAL.replace(from, to)).unwrap_err();
            assert!(e.contains("policy.toml") && e.contains(field), "{to}: {e}");
        }
        // offset + steps must not overflow.
        let e = parse(&MINIMAL.replace(
            "dim = 14",
            "dim = 14\noffset = 1\nsteps = 18446744073709551615",
        ))
        .unwrap_err();
        assert!(e.contains("action.steps"), "{e}");
    }

    #[test]
    fn a_directory_or_fifo_is_not_read_as_policy_toml() {
        let dir = std::env::temp_dir().join(format!("pkg-dir-test-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("policy.toml")).unwrap();
        let e = PackageConfig::read(&dir).unwrap_err();
        let cause = std::error::Error::source(&e).map(|c| c.to_string());
        assert_eq!(
            cause.as_deref(),
            Some("is a directory, not a regular file"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(128))]
        /// Any count set to any value parses to a bounded package or a clean error.
        #[test]
        fn any_count_is_bounded_or_refused(which in 0usize..5, v in proptest::prelude::any::<u64>(), small in proptest::prelude::any::<bool>()) {
            let v = if small { v % 64 } else { v >> 1 };
            let text = match which {
                0 => format!("{MINIMAL}[runtime]\nthreads = {v}\n"),
                1 => MINIMAL.replace("height = 8", &format!("height = {v}")),
                2 => MINIMAL.replace("horizon = 4", &format!("horizon = {v}")),
                3 => MINIMAL.replace("dim = 14", &format!("dim = 14\noffset = {v}")),
                _ => MINIMAL.replace("dim = 16", &format!("dim = {v}")),
            };
            if let Ok(p) = parse(&text) {
                proptest::prop_assert!(p.threads <= MAX_THREADS && p.image.height <= MAX_IMAGE_SIDE);
                proptest::prop_assert!(p.horizon <= MAX_HORIZON && p.embedding_dim <= MAX_DIM * 16);
            }
        }
    }
}
