//! Trajectories: one `*.safetensors` file each (SPEC.md section 1).
//!
//! | tensor | dtype | shape |
//! |---|---|---|
//! | `embeddings` | F32 or F16 | `[T, C, D]` |
//! | `actions` | F32 | `[T, A]` |
//! | `proposals` | F32 | `[T, H', A]`, `H' >= H_r` |
//!
//! Loading validates everything SPEC.md section 1 lists and names the file in every error.

use std::fmt;
use std::path::{Path, PathBuf};

use safetensors::{Dtype as StDtype, SafeTensors};

/// Where a trajectory came from (`__metadata__` key `source`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// A teleoperated demonstration.
    Demo,
    /// An operator segment recorded during deployment.
    Intervention,
}

impl fmt::Display for Source {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Source::Demo => "demo",
            Source::Intervention => "intervention",
        })
    }
}

/// Optional `__metadata__` of a trajectory file.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TrajectoryMeta {
    /// Task label (`task`); a memory can be restricted to one task's entries.
    pub task: Option<String>,
    /// `demo` or `intervention` (`source`).
    pub source: Option<Source>,
    /// Whether the rollout succeeded (`success`).
    pub success: Option<bool>,
}

/// What a caller needs from a trajectory file; anything required but absent is an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// A memory input: `embeddings` and `actions` (proposals are ignored).
    Memory,
    /// A calibration or replay input: `embeddings` and `proposals` with `H' >= chunk_steps`.
    Query {
        /// `H_r`: the proposal horizon needed.
        chunk_steps: usize,
    },
}

/// Why a trajectory file was refused.
#[derive(Debug, thiserror::Error)]
pub enum TrajectoryErrorKind {
    /// The file could not be opened or read.
    #[error("cannot read: {0}")]
    Io(#[from] std::io::Error),
    /// The file is not a valid safetensors file.
    #[error("not a valid safetensors file: {0}")]
    Format(String),
    /// A required tensor is absent.
    #[error("missing tensor `{name}` ({role})")]
    MissingTensor {
        /// The tensor name.
        name: &'static str,
        /// Why it is required.
        role: &'static str,
    },
    /// A tensor has an unsupported dtype.
    #[error("tensor `{name}` has dtype {found}, expected {expected}")]
    WrongDtype {
        /// The tensor name.
        name: &'static str,
        /// The dtype in the file.
        found: String,
        /// The accepted dtypes.
        expected: &'static str,
    },
    /// A tensor has the wrong number of dimensions.
    #[error(
        "tensor `{name}` has rank {found} (shape {shape:?}), expected rank {expected} {layout}"
    )]
    WrongRank {
        /// The tensor name.
        name: &'static str,
        /// The rank in the file.
        found: usize,
        /// The shape in the file.
        shape: Vec<usize>,
        /// The expected rank.
        expected: usize,
        /// The expected layout, e.g. `[T, C, D]`.
        layout: &'static str,
    },
    /// Two tensors of the same file disagree on a size.
    #[error("tensor `{name}` has {what} = {found} but `embeddings` has {expected}")]
    Inconsistent {
        /// The tensor name.
        name: &'static str,
        /// Which size, e.g. `T` or `A`.
        what: &'static str,
        /// The size in this tensor.
        found: usize,
        /// The size in `embeddings`.
        expected: usize,
    },
    /// A size is zero where it may not be (`C`, `D`, `A`).
    #[error("tensor `{name}` has {what} = 0")]
    EmptyDimension {
        /// The tensor name.
        name: &'static str,
        /// Which size.
        what: &'static str,
    },
    /// The file disagrees with the other files (or the memory) on `C`, `D` or `A`.
    #[error("{what} = {found}, but {reference} has {what} = {expected}")]
    Disagrees {
        /// `C`, `D` or `A`.
        what: &'static str,
        /// The value in this file.
        found: usize,
        /// The value everyone else has.
        expected: usize,
        /// Where the expected value comes from (another file, the memory, the config).
        reference: String,
    },
    /// The proposals are shorter than `H_r`.
    #[error("tensor `proposals` has H' = {found} steps, fewer than H_r = {needed}")]
    HorizonTooShort {
        /// `H'` in the file.
        found: usize,
        /// `H_r`.
        needed: usize,
    },
    /// A NaN or infinite value.
    #[error("tensor `{name}` holds a non-finite value ({value}) at index {index:?}")]
    NonFinite {
        /// The tensor name.
        name: &'static str,
        /// The multi-index of the first such value.
        index: Vec<usize>,
        /// The value (NaN, inf or -inf).
        value: f32,
    },
    /// A camera-view embedding of length zero, which has no direction.
    #[error("embedding of step {step}, view {view} has zero length")]
    ZeroView {
        /// The step `t`.
        step: usize,
        /// The view `c`.
        view: usize,
    },
    /// A `__metadata__` value that is not allowed.
    #[error("metadata `{key}` = {value:?}, expected {expected}")]
    BadMetadata {
        /// The key.
        key: &'static str,
        /// The value in the file.
        value: String,
        /// The allowed values.
        expected: &'static str,
    },
}

/// A trajectory file that was refused: the file and the reason.
#[derive(Debug, thiserror::Error)]
#[error("{}: {kind}", path.display())]
pub struct TrajectoryError {
    /// The offending file.
    pub path: PathBuf,
    /// What is wrong with it.
    pub kind: TrajectoryErrorKind,
}

impl TrajectoryError {
    fn new(path: &Path, kind: TrajectoryErrorKind) -> Self {
        Self {
            path: path.to_path_buf(),
            kind,
        }
    }
}

/// Errors of expanding trajectory arguments into files.
#[derive(Debug, thiserror::Error)]
pub enum PathsError {
    /// A path does not exist or cannot be listed.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// The IO error.
        source: std::io::Error,
    },
    /// A directory holds no `*.safetensors` file.
    #[error("directory {} holds no *.safetensors file", .0.display())]
    EmptyDirectory(PathBuf),
    /// No argument was given.
    #[error("no trajectory files given")]
    Nothing,
}

/// Expands trajectory arguments: a directory means every `*.safetensors` in it sorted by file
/// name; arguments keep their order (SPEC.md section 1).
pub fn expand_paths<P: AsRef<Path>>(args: &[P]) -> Result<Vec<PathBuf>, PathsError> {
    let mut out = Vec::new();
    for arg in args {
        let path = arg.as_ref();
        let meta = std::fs::metadata(path).map_err(|source| PathsError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        if meta.is_dir() {
            let mut files = Vec::new();
            let entries = std::fs::read_dir(path).map_err(|source| PathsError::Io {
                path: path.to_path_buf(),
                source,
            })?;
            for entry in entries {
                let entry = entry.map_err(|source| PathsError::Io {
                    path: path.to_path_buf(),
                    source,
                })?;
                let p = entry.path();
                if p.extension().is_some_and(|e| e == "safetensors") && p.is_file() {
                    files.push(p);
                }
            }
            if files.is_empty() {
                return Err(PathsError::EmptyDirectory(path.to_path_buf()));
            }
            files.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
            out.extend(files);
        } else {
            out.push(path.to_path_buf());
        }
    }
    if out.is_empty() {
        return Err(PathsError::Nothing);
    }
    Ok(out)
}

/// Sizes of a trajectory, read from its header alone.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TrajectoryShape {
    /// `T`: recorded steps.
    pub steps: usize,
    /// `C`: camera views.
    pub views: usize,
    /// `D`: embedding width.
    pub dim: usize,
    /// `A`: action width (from `actions`, else from `proposals`).
    pub action_dim: Option<usize>,
    /// `H'`: proposal horizon, if the file has proposals.
    pub horizon: Option<usize>,
}

/// A loaded, validated trajectory.
#[derive(Debug, Clone)]
pub struct Trajectory {
    /// The file stem.
    pub name: String,
    /// The file it came from.
    pub path: PathBuf,
    /// `__metadata__`.
    pub meta: TrajectoryMeta,
    /// `T`.
    pub steps: usize,
    /// `C`.
    pub views: usize,
    /// `D`.
    pub dim: usize,
    /// `A` (0 if the file has neither actions nor proposals, which validation refuses).
    pub action_dim: usize,
    /// `[T][C][D]` as stored (f16 widened exactly), not normalised.
    pub embeddings: Vec<f32>,
    /// `[T][A]`, when present.
    pub actions: Option<Vec<f32>>,
    /// `H'` and `[T][H'][A]`, when present.
    pub proposals: Option<(usize, Vec<f32>)>,
}

impl Trajectory {
    /// The `C x D` embeddings of step `t`.
    pub fn step_embeddings(&self, t: usize) -> &[f32] {
        let n = self.views * self.dim;
        &self.embeddings[t * n..(t + 1) * n]
    }

    /// The proposed chunk of step `t`, `[H'][A]`.
    pub fn proposal(&self, t: usize) -> Option<&[f32]> {
        self.proposals.as_ref().map(|(h, p)| {
            let n = h * self.action_dim;
            &p[t * n..(t + 1) * n]
        })
    }

    /// Builds a trajectory from arrays in memory (tests, simulators, recorders), with the same
    /// validation as a file. `name` doubles as the path in error messages.
    #[allow(clippy::too_many_arguments)]
    pub fn from_parts(
        name: &str,
        meta: TrajectoryMeta,
        steps: usize,
        views: usize,
        dim: usize,
        action_dim: usize,
        embeddings: Vec<f32>,
        actions: Option<Vec<f32>>,
        proposals: Option<(usize, Vec<f32>)>,
    ) -> Result<Self, TrajectoryError> {
        let path = PathBuf::from(name);
        let err = |kind| TrajectoryError::new(&path, kind);
        if embeddings.len() != steps * views * dim {
            return Err(err(TrajectoryErrorKind::Format(format!(
                "embeddings hold {} values, expected T*C*D = {}",
                embeddings.len(),
                steps * views * dim
            ))));
        }
        if let Some(a) = &actions {
            if a.len() != steps * action_dim {
                return Err(err(TrajectoryErrorKind::Format(format!(
                    "actions hold {} values, expected T*A = {}",
                    a.len(),
                    steps * action_dim
                ))));
            }
        }
        if let Some((h, p)) = &proposals {
            if p.len() != steps * h * action_dim {
                return Err(err(TrajectoryErrorKind::Format(format!(
                    "proposals hold {} values, expected T*H'*A = {}",
                    p.len(),
                    steps * h * action_dim
                ))));
            }
        }
        let t = Trajectory {
            name: name.to_string(),
            path: path.clone(),
            meta,
            steps,
            views,
            dim,
            action_dim,
            embeddings,
            actions,
            proposals,
        };
        t.check_values().map_err(err)?;
        Ok(t)
    }

    /// Loads and validates a trajectory file for a role.
    pub fn load(path: &Path, role: Role) -> Result<Self, TrajectoryError> {
        let err = |kind| TrajectoryError::new(path, kind);
        let file = fileio::open_input(path).map_err(|e| err(e.into()))?;
        // SAFETY: the file is mapped read-only and only read while mapped; a concurrent writer
        // truncating it is outside our contract (as with any mmap reader).
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| err(e.into()))?;
        Self::from_bytes(&map, path, role)
    }

    /// Decodes and validates the bytes of a trajectory file for a role; `path` names it in
    /// errors (and its stem is the trajectory's name). [`Trajectory::load`] without the file.
    pub fn from_bytes(map: &[u8], path: &Path, role: Role) -> Result<Self, TrajectoryError> {
        let err = |kind| TrajectoryError::new(path, kind);
        let st = SafeTensors::deserialize(map)
            .map_err(|e| err(TrajectoryErrorKind::Format(fileio::shorten(&e.to_string()))))?;
        let (_, header) = SafeTensors::read_metadata(map)
            .map_err(|e| err(TrajectoryErrorKind::Format(fileio::shorten(&e.to_string()))))?;
        let meta = parse_meta(header.metadata().as_ref()).map_err(err)?;
        let shape = shape_of(&st, role).map_err(err)?;

        let emb_view = st.tensor("embeddings").expect("checked by shape_of");
        let embeddings = match emb_view.dtype() {
            StDtype::F32 => decode_f32(emb_view.data()),
            StDtype::F16 => emb_view
                .data()
                .chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            _ => unreachable!("checked by shape_of"),
        };
        let actions = match role {
            Role::Memory => Some(decode_f32(st.tensor("actions").expect("checked").data())),
            Role::Query { .. } => st.tensor("actions").ok().map(|v| decode_f32(v.data())),
        };
        let proposals = match role {
            Role::Query { .. } => {
                let v = st.tensor("proposals").expect("checked");
                Some((v.shape()[1], decode_f32(v.data())))
            }
            Role::Memory => None,
        };
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let t = Trajectory {
            name,
            path: path.to_path_buf(),
            meta,
            steps: shape.steps,
            views: shape.views,
            dim: shape.dim,
            action_dim: shape.action_dim.unwrap_or(0),
            embeddings,
            actions,
            proposals,
        };
        t.check_values().map_err(err)?;
        Ok(t)
    }

    /// Reads only the header of a trajectory file and checks the shapes for a role.
    pub fn inspect(
        path: &Path,
        role: Role,
    ) -> Result<(TrajectoryShape, TrajectoryMeta), TrajectoryError> {
        let err = |kind| TrajectoryError::new(path, kind);
        let file = fileio::open_input(path).map_err(|e| err(e.into()))?;
        // SAFETY: read-only map, read while mapped (see `load`).
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| err(e.into()))?;
        let st = SafeTensors::deserialize(&map)
            .map_err(|e| err(TrajectoryErrorKind::Format(fileio::shorten(&e.to_string()))))?;
        let (_, header) = SafeTensors::read_metadata(&map)
            .map_err(|e| err(TrajectoryErrorKind::Format(fileio::shorten(&e.to_string()))))?;
        let meta = parse_meta(header.metadata().as_ref()).map_err(err)?;
        Ok((shape_of(&st, role).map_err(err)?, meta))
    }

    /// Writes the trajectory as a safetensors file (temporary name, then rename), embeddings
    /// as F32 or F16. Metadata keys are written only when set.
    pub fn save(&self, path: &Path, embeddings_f16: bool) -> Result<(), TrajectoryError> {
        use safetensors::tensor::TensorView;
        let err = |e: std::io::Error| TrajectoryError::new(path, e.into());
        let (t, c, d, a) = (self.steps, self.views, self.dim, self.action_dim);
        let emb_bytes: Vec<u8> = if embeddings_f16 {
            self.embeddings
                .iter()
                .flat_map(|x| half::f16::from_f32(*x).to_le_bytes())
                .collect()
        } else {
            self.embeddings
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect()
        };
        let act_bytes: Option<Vec<u8>> = self
            .actions
            .as_ref()
            .map(|v| v.iter().flat_map(|x| x.to_le_bytes()).collect());
        let prop_bytes: Option<(usize, Vec<u8>)> = self
            .proposals
            .as_ref()
            .map(|(h, v)| (*h, v.iter().flat_map(|x| x.to_le_bytes()).collect()));
        let bad = |e: safetensors::SafeTensorError| {
            TrajectoryError::new(path, TrajectoryErrorKind::Format(e.to_string()))
        };
        let mut views = vec![(
            "embeddings".to_string(),
            TensorView::new(
                if embeddings_f16 {
                    StDtype::F16
                } else {
                    StDtype::F32
                },
                vec![t, c, d],
                &emb_bytes,
            )
            .map_err(bad)?,
        )];
        if let Some(b) = &act_bytes {
            views.push((
                "actions".to_string(),
                TensorView::new(StDtype::F32, vec![t, a], b).map_err(bad)?,
            ));
        }
        if let Some((h, b)) = &prop_bytes {
            views.push((
                "proposals".to_string(),
                TensorView::new(StDtype::F32, vec![t, *h, a], b).map_err(bad)?,
            ));
        }
        let mut meta = std::collections::HashMap::new();
        if let Some(task) = &self.meta.task {
            meta.insert("task".to_string(), task.clone());
        }
        if let Some(source) = self.meta.source {
            meta.insert("source".to_string(), source.to_string());
        }
        if let Some(success) = self.meta.success {
            meta.insert("success".to_string(), success.to_string());
        }
        let bytes = safetensors::serialize(views, Some(meta)).map_err(bad)?;
        // Temp + rename; only a regular file is replaced (see `fileio`).
        fileio::write_atomic(path, &bytes).map_err(err)
    }

    /// NaN/Inf and zero-length views (SPEC.md section 1).
    fn check_values(&self) -> Result<(), TrajectoryErrorKind> {
        let (c, d, a) = (self.views, self.dim, self.action_dim);
        if let Some(i) = self.embeddings.iter().position(|v| !v.is_finite()) {
            return Err(TrajectoryErrorKind::NonFinite {
                name: "embeddings",
                index: vec![i / (c * d), (i / d) % c, i % d],
                value: self.embeddings[i],
            });
        }
        if let Some(actions) = &self.actions {
            if let Some(i) = actions.iter().position(|v| !v.is_finite()) {
                return Err(TrajectoryErrorKind::NonFinite {
                    name: "actions",
                    index: vec![i / a, i % a],
                    value: actions[i],
                });
            }
        }
        if let Some((h, p)) = &self.proposals {
            if let Some(i) = p.iter().position(|v| !v.is_finite()) {
                return Err(TrajectoryErrorKind::NonFinite {
                    name: "proposals",
                    index: vec![i / (h * a), (i / a) % h, i % a],
                    value: p[i],
                });
            }
        }
        for (row, v) in self.embeddings.chunks_exact(d).enumerate() {
            if v.iter().all(|&x| x == 0.0) {
                return Err(TrajectoryErrorKind::ZeroView {
                    step: row / c,
                    view: row % c,
                });
            }
        }
        Ok(())
    }
}

fn decode_f32(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

fn parse_meta(
    meta: Option<&std::collections::HashMap<String, String>>,
) -> Result<TrajectoryMeta, TrajectoryErrorKind> {
    let mut out = TrajectoryMeta::default();
    let Some(meta) = meta else { return Ok(out) };
    if let Some(task) = meta.get("task") {
        out.task = Some(task.clone());
    }
    if let Some(source) = meta.get("source") {
        out.source = Some(match source.as_str() {
            "demo" => Source::Demo,
            "intervention" => Source::Intervention,
            _ => {
                return Err(TrajectoryErrorKind::BadMetadata {
                    key: "source",
                    value: source.clone(),
                    expected: "`demo` or `intervention`",
                })
            }
        });
    }
    if let Some(success) = meta.get("success") {
        out.success = Some(match success.as_str() {
            "true" => true,
            "false" => false,
            _ => {
                return Err(TrajectoryErrorKind::BadMetadata {
                    key: "success",
                    value: success.clone(),
                    expected: "`true` or `false`",
                })
            }
        });
    }
    Ok(out)
}

fn shape_of(st: &SafeTensors<'_>, role: Role) -> Result<TrajectoryShape, TrajectoryErrorKind> {
    use TrajectoryErrorKind as K;
    let emb = st.tensor("embeddings").map_err(|_| K::MissingTensor {
        name: "embeddings",
        role: "every trajectory needs its view embeddings [T, C, D]",
    })?;
    if !matches!(emb.dtype(), StDtype::F32 | StDtype::F16) {
        return Err(K::WrongDtype {
            name: "embeddings",
            found: format!("{:?}", emb.dtype()),
            expected: "F32 or F16",
        });
    }
    let shape = emb.shape();
    check_dims(
        "embeddings",
        shape,
        "[T, C, D]",
        None,
        &[(1, "C"), (2, "D")],
    )?;
    let (steps, views, dim) = (shape[0], shape[1], shape[2]);
    let mut action_dim = None;
    let actions = st.tensor("actions").ok();
    if actions.is_none() && role == Role::Memory {
        return Err(K::MissingTensor {
            name: "actions",
            role: "memory trajectories need their recorded actions [T, A]",
        });
    }
    if let Some(a) = actions {
        check_f32("actions", &a)?;
        let s = a.shape();
        check_dims("actions", s, "[T, A]", Some(steps), &[(1, "A")])?;
        action_dim = Some(s[1]);
    }
    let mut horizon = None;
    let proposals = st.tensor("proposals").ok();
    if let Role::Query { chunk_steps } = role {
        let p = proposals.ok_or(K::MissingTensor {
            name: "proposals",
            role: "calibration and replay trajectories need the policy's proposals [T, H', A]",
        })?;
        check_f32("proposals", &p)?;
        let s = p.shape();
        check_dims("proposals", s, "[T, H', A]", Some(steps), &[(2, "A")])?;
        if let Some(a) = action_dim {
            if s[2] != a {
                return Err(K::Disagrees {
                    what: "A",
                    found: s[2],
                    expected: a,
                    reference: "its own `actions` tensor".into(),
                });
            }
        }
        if s[1] < chunk_steps {
            return Err(K::HorizonTooShort {
                found: s[1],
                needed: chunk_steps,
            });
        }
        action_dim = Some(s[2]);
        horizon = Some(s[1]);
    }
    Ok(TrajectoryShape {
        steps,
        views,
        dim,
        action_dim,
        horizon,
    })
}

/// Checks a tensor's rank against `layout` (one axis per comma), its first axis against
/// `steps` when given, and that each listed axis is not empty.
fn check_dims(
    name: &'static str,
    shape: &[usize],
    layout: &'static str,
    steps: Option<usize>,
    nonempty: &[(usize, &'static str)],
) -> Result<(), TrajectoryErrorKind> {
    use TrajectoryErrorKind as K;
    let rank = layout.split(',').count();
    if shape.len() != rank {
        return Err(K::WrongRank {
            name,
            found: shape.len(),
            shape: shape.to_vec(),
            expected: rank,
            layout,
        });
    }
    if let Some(steps) = steps {
        if shape[0] != steps {
            return Err(K::Inconsistent {
                name,
                what: "T",
                found: shape[0],
                expected: steps,
            });
        }
    }
    match nonempty.iter().find(|(axis, _)| shape[*axis] == 0) {
        Some(&(_, what)) => Err(K::EmptyDimension { name, what }),
        None => Ok(()),
    }
}

fn check_f32(
    name: &'static str,
    v: &safetensors::tensor::TensorView<'_>,
) -> Result<(), TrajectoryErrorKind> {
    if v.dtype() != StDtype::F32 {
        return Err(TrajectoryErrorKind::WrongDtype {
            name,
            found: format!("{:?}", v.dtype()),
            expected: "F32",
        });
    }
    Ok(())
}

/// Checks that trajectories agree with each other (or with a reference) on `C`, `D` and `A`.
///
/// `reference` gives the expected `(C, D, A)` and where it comes from; without one, the first
/// trajectory is the reference.
pub fn check_agreement<'a>(
    items: impl IntoIterator<Item = (&'a Path, &'a TrajectoryShape)>,
    reference: Option<((usize, usize, usize), String)>,
) -> Result<(), TrajectoryError> {
    let mut reference = reference;
    for (path, shape) in items {
        let a = shape.action_dim.unwrap_or(0);
        match &reference {
            None => reference = Some(((shape.views, shape.dim, a), format!("{}", path.display()))),
            Some(((c, d, ra), origin)) => {
                for (what, found, expected) in
                    [("C", shape.views, *c), ("D", shape.dim, *d), ("A", a, *ra)]
                {
                    if found != expected {
                        return Err(TrajectoryError::new(
                            path,
                            TrajectoryErrorKind::Disagrees {
                                what,
                                found,
                                expected,
                                reference: origin.clone(),
                            },
                        ));
                    }
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::tensor::TensorView;

    /// Writes a safetensors file with arbitrary tensors (possibly malformed for our schema).
    pub(crate) fn write_raw(
        path: &Path,
        tensors: &[(&str, StDtype, Vec<usize>, Vec<u8>)],
        meta: &[(&str, &str)],
    ) {
        let views: Vec<(String, TensorView<'_>)> = tensors
            .iter()
            .map(|(n, dt, shape, bytes)| {
                (
                    n.to_string(),
                    TensorView::new(*dt, shape.clone(), bytes).unwrap(),
                )
            })
            .collect();
        let meta = meta
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        std::fs::write(path, safetensors::serialize(views, Some(meta)).unwrap()).unwrap();
    }

    fn f32s(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    /// A valid query trajectory: T = 4, C = 2, D = 3, A = 2, H' = 3.
    fn valid() -> Vec<(&'static str, StDtype, Vec<usize>, Vec<u8>)> {
        let emb: Vec<f32> = (0..24).map(|i| (i % 5) as f32 + 1.0).collect();
        vec![
            ("embeddings", StDtype::F32, vec![4, 2, 3], f32s(&emb)),
            ("actions", StDtype::F32, vec![4, 2], f32s(&[0.0; 8])),
            ("proposals", StDtype::F32, vec![4, 3, 2], f32s(&[0.5; 24])),
        ]
    }

    fn load_err(
        tensors: Vec<(&str, StDtype, Vec<usize>, Vec<u8>)>,
        meta: &[(&str, &str)],
        role: Role,
    ) -> String {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad_file.safetensors");
        write_raw(&p, &tensors, meta);
        let e = Trajectory::load(&p, role).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("bad_file.safetensors"),
            "error must name the file: {msg}"
        );
        msg
    }

    const Q: Role = Role::Query { chunk_steps: 3 };

    #[test]
    fn loads_a_valid_file_with_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ep_07.safetensors");
        write_raw(
            &p,
            &valid(),
            &[
                ("task", "fold"),
                ("source", "intervention"),
                ("success", "true"),
            ],
        );
        let t = Trajectory::load(&p, Q).unwrap();
        assert_eq!(
            (t.name.as_str(), t.steps, t.views, t.dim, t.action_dim),
            ("ep_07", 4, 2, 3, 2)
        );
        assert_eq!(t.meta.task.as_deref(), Some("fold"));
        assert_eq!(t.meta.source, Some(Source::Intervention));
        assert_eq!(t.meta.success, Some(true));
        assert_eq!(t.proposal(1).unwrap().len(), 6);
        assert_eq!(t.step_embeddings(0), &[1.0, 2.0, 3.0, 4.0, 5.0, 1.0]);
    }

    #[test]
    fn f16_embeddings_are_widened_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("h.safetensors");
        let mut t = valid();
        let vals: Vec<f32> = (0..24).map(|i| 0.1 * (i + 1) as f32).collect();
        t[0] = (
            "embeddings",
            StDtype::F16,
            vec![4, 2, 3],
            vals.iter()
                .flat_map(|x| half::f16::from_f32(*x).to_le_bytes())
                .collect(),
        );
        write_raw(&p, &t, &[]);
        let got = Trajectory::load(&p, Q).unwrap();
        for (g, v) in got.embeddings.iter().zip(&vals) {
            assert_eq!(*g, half::f16::from_f32(*v).to_f32());
        }
    }

    #[test]
    fn every_bad_input_names_the_problem() {
        // Missing tensors.
        let mut t = valid();
        t.remove(0);
        assert!(load_err(t, &[], Q).contains("missing tensor `embeddings`"));
        let mut t = valid();
        t.remove(1);
        assert!(load_err(t, &[], Role::Memory).contains("missing tensor `actions`"));
        let mut t = valid();
        t.remove(2);
        assert!(load_err(t, &[], Q).contains("missing tensor `proposals`"));
        // Wrong rank.
        let mut t = valid();
        t[0].2 = vec![4, 6];
        assert!(load_err(t, &[], Q).contains("`embeddings` has rank 2"));
        let mut t = valid();
        t[1].2 = vec![8];
        assert!(load_err(t, &[], Role::Memory).contains("`actions` has rank 1"));
        let mut t = valid();
        t[2].2 = vec![4, 6];
        assert!(load_err(t, &[], Q).contains("`proposals` has rank 2"));
        // Wrong dtype.
        let mut t = valid();
        t[1] = ("actions", StDtype::F64, vec![4, 1], f32s(&[0.0; 8]));
        assert!(load_err(t, &[], Role::Memory).contains("dtype F64"));
        // T disagreeing inside a file.
        let mut t = valid();
        t[1] = ("actions", StDtype::F32, vec![2, 4], f32s(&[0.0; 8]));
        let m = load_err(t, &[], Role::Memory);
        assert!(m.contains("T = 2") && m.contains("embeddings"), "{m}");
        // H' < H_r.
        let m = load_err(valid(), &[], Role::Query { chunk_steps: 4 });
        assert!(m.contains("H' = 3") && m.contains("H_r = 4"), "{m}");
        // NaN and Inf.
        let mut t = valid();
        let mut emb: Vec<f32> = vec![1.0; 24];
        emb[13] = f32::NAN;
        t[0].3 = f32s(&emb);
        let m = load_err(t, &[], Q);
        assert!(m.contains("non-finite") && m.contains("[2, 0, 1]"), "{m}");
        let mut t = valid();
        let mut p = vec![0.5f32; 24];
        p[7] = f32::INFINITY;
        t[2].3 = f32s(&p);
        assert!(load_err(t, &[], Q).contains("`proposals` holds a non-finite value (inf)"));
        let mut t = valid();
        t[1].3 = f32s(&[0.0, 0.0, f32::NEG_INFINITY, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert!(load_err(t, &[], Role::Memory)
            .contains("`actions` holds a non-finite value (-inf) at index [1, 0]"));
        // Zero-length view.
        let mut t = valid();
        let mut emb: Vec<f32> = vec![1.0; 24];
        emb[9..12].fill(0.0);
        t[0].3 = f32s(&emb);
        assert!(load_err(t, &[], Q).contains("step 1, view 1 has zero length"));
        // Metadata.
        assert!(load_err(valid(), &[("source", "robot")], Q).contains("metadata `source`"));
        assert!(load_err(valid(), &[("success", "yes")], Q).contains("metadata `success`"));
    }

    #[test]
    fn not_a_safetensors_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("junk.safetensors");
        std::fs::write(&p, b"definitely not safetensors").unwrap();
        let e = Trajectory::load(&p, Role::Memory).unwrap_err().to_string();
        assert!(
            e.contains("junk.safetensors") && e.contains("not a valid safetensors"),
            "{e}"
        );
        let e = Trajectory::load(&dir.path().join("absent.safetensors"), Role::Memory)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("absent.safetensors") && e.contains("cannot read"),
            "{e}"
        );
    }

    #[test]
    fn directories_expand_sorted_and_arguments_keep_order() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("d");
        std::fs::create_dir(&sub).unwrap();
        for n in ["b.safetensors", "a.safetensors", "c.txt", "a10.safetensors"] {
            std::fs::write(sub.join(n), b"").unwrap();
        }
        let single = dir.path().join("z.safetensors");
        std::fs::write(&single, b"").unwrap();
        let got = expand_paths(&[single.clone(), sub.clone()]).unwrap();
        let names: Vec<String> = got
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(
            names,
            [
                "z.safetensors",
                "a.safetensors",
                "a10.safetensors",
                "b.safetensors"
            ]
        );
        let empty = dir.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        assert!(matches!(
            expand_paths(&[empty]),
            Err(PathsError::EmptyDirectory(_))
        ));
    }

    #[test]
    fn save_then_load_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("rt.safetensors");
        let t = Trajectory::from_parts(
            "rt",
            TrajectoryMeta {
                task: Some("t1".into()),
                source: Some(Source::Demo),
                success: Some(false),
            },
            2,
            1,
            2,
            1,
            vec![1.0, 2.0, 3.0, 4.0],
            Some(vec![0.5, 0.25]),
            Some((1, vec![0.1, 0.2])),
        )
        .unwrap();
        t.save(&p, false).unwrap();
        let back = Trajectory::load(&p, Role::Query { chunk_steps: 1 }).unwrap();
        assert_eq!(back.embeddings, t.embeddings);
        assert_eq!(back.actions, t.actions);
        assert_eq!(back.proposals, t.proposals);
        assert_eq!(back.meta, t.meta);
    }
}
