//! Recordings as a LeRobot dataset, format v3.0 (what LeRobot 0.4's `LeRobotDataset` loads):
//!
//! ```text
//! meta/info.json                          codebase_version "v3.0", fps, features, totals
//! meta/stats.json                         min, max, mean, std, count per feature
//! meta/tasks.parquet                      task_index, indexed by the task string (pandas)
//! meta/episodes/chunk-000/file-000.parquet  episode_index, tasks, length, data file, row range
//! data/chunk-CCC/file-FFF.parquet         one row per frame
//! ```
//!
//! One recording is one episode, one `/step` row with its frames one dataset frame. Columns:
//! `observation.images.<camera>` (`image` features: the recording's JPEG files, stored as
//! they are in `struct<bytes, path>`, which `datasets.Image` decodes; no video, so nothing
//! needs a video decoder), `observation.state` (28 f32), `action` (14 f32), `intervention`
//! (int64: 0 for demonstrations, 1 for intervention segments, and for rollouts 1 on the steps
//! the operator executed), optionally `sample_weight` (float64, from an adaptation manifest),
//! and LeRobot's `timestamp` (`frame_index / fps`), `frame_index`, `episode_index`, `index`,
//! `task_index`. Episodes are never split across data files; a file is closed after the
//! episode that takes it past `data_file_mb`.
//!
//! Image statistics are per channel on the [0, 1] scale over at most `stats_frames` frames of
//! each episode (evenly spaced, as LeRobot samples), all other statistics over every frame.

use super::parquet::{Column, ParquetFile, Table};
use crate::recording::{decode_compressed_image, decode_jpeg, Kind, Recording, RecordingError};
use robot::rig::Authority;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// LeRobot's `chunks_size`: files per chunk directory.
pub const CHUNKS_SIZE: u64 = 1000;

/// Settings of an export.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportOptions {
    /// `robot_type` of `info.json`.
    pub robot_type: String,
    /// A data file is closed after the episode that takes it past this many MB.
    pub data_file_mb: u64,
    /// Frames per episode sampled for image statistics.
    pub stats_frames: usize,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            robot_type: "piper_bimanual".into(),
            data_file_mb: 100,
            stats_frames: 100,
        }
    }
}

/// One recording to export.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportInput {
    /// The recording.
    pub path: PathBuf,
    /// Per-frame sampling weight (from an adaptation manifest): every input has one or none.
    pub sample_weight: Option<f64>,
    /// Frames from this one on get weight 0 (not the start of a valid example; a manifest's
    /// full-window rule).
    pub valid_examples: Option<u64>,
}

impl ExportInput {
    /// A manifest's trajectories, each with its sampling weight and its valid examples.
    pub fn of_manifest(m: &crate::adapt::Manifest) -> Vec<ExportInput> {
        m.trajectories
            .iter()
            .map(|e| ExportInput {
                path: e.path.clone(),
                sample_weight: Some(e.sample_weight),
                valid_examples: Some(e.examples),
            })
            .collect()
    }

    /// Recordings without weights.
    pub fn of_recordings(paths: &[PathBuf]) -> Vec<ExportInput> {
        paths
            .iter()
            .map(|p| ExportInput {
                path: p.clone(),
                sample_weight: None,
                valid_examples: None,
            })
            .collect()
    }
}

/// What was written.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExportSummary {
    /// Episodes.
    pub episodes: u64,
    /// Frames.
    pub frames: u64,
    /// Distinct tasks.
    pub tasks: u64,
    /// Data files.
    pub data_files: u64,
}

/// Why an export failed (nothing is left at the output path).
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// A recording could not be read.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The recordings cannot form one dataset.
    #[error("{path}: {reason}")]
    Input {
        /// The recording.
        path: String,
        /// Why.
        reason: String,
    },
    /// Writing failed.
    #[error("{path}: {reason}")]
    Write {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

/// Running min/max/sum/sum of squares per dimension.
#[derive(Debug, Clone)]
struct Stats {
    min: Vec<f64>,
    max: Vec<f64>,
    sum: Vec<f64>,
    sq: Vec<f64>,
    count: u64,
}

impl Stats {
    fn new(n: usize) -> Self {
        Stats {
            min: vec![f64::INFINITY; n],
            max: vec![f64::NEG_INFINITY; n],
            sum: vec![0.0; n],
            sq: vec![0.0; n],
            count: 0,
        }
    }
    fn add(&mut self, row: impl IntoIterator<Item = f64>) {
        for (i, v) in row.into_iter().enumerate() {
            self.min[i] = self.min[i].min(v);
            self.max[i] = self.max[i].max(v);
            self.sum[i] += v;
            self.sq[i] += v * v;
        }
        self.count += 1;
    }
    fn mean(&self) -> Vec<f64> {
        self.sum
            .iter()
            .map(|s| s / self.count.max(1) as f64)
            .collect()
    }
    fn std(&self) -> Vec<f64> {
        let n = self.count.max(1) as f64;
        self.sum
            .iter()
            .zip(&self.sq)
            .map(|(s, q)| (q / n - (s / n) * (s / n)).max(0.0).sqrt())
            .collect()
    }
    /// LeRobot's layout: `[n]` for vectors; for images `[3][1][1]`.
    fn json(&self, image: bool, integer: bool) -> Value {
        let shape = |v: Vec<f64>| -> Value {
            if image {
                json!(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>())
            } else {
                json!(v)
            }
        };
        let ints = |v: &[f64]| -> Value {
            if integer {
                json!(v.iter().map(|x| *x as i64).collect::<Vec<_>>())
            } else {
                shape(v.to_vec())
            }
        };
        json!({
            "min": ints(&self.min),
            "max": ints(&self.max),
            "mean": shape(self.mean()),
            "std": shape(self.std()),
            "count": [self.count],
        })
    }
}

/// Image statistics: per channel over the pixels of sampled frames, on [0, 1].
#[derive(Debug, Clone)]
struct ImageStats {
    min: [f64; 3],
    max: [f64; 3],
    sum: [f64; 3],
    sq: [f64; 3],
    pixels: u64,
    frames: u64,
}

impl ImageStats {
    fn new() -> Self {
        ImageStats {
            min: [f64::INFINITY; 3],
            max: [f64::NEG_INFINITY; 3],
            sum: [0.0; 3],
            sq: [0.0; 3],
            pixels: 0,
            frames: 0,
        }
    }
    fn add(&mut self, rgb: &[u8]) {
        let mut hist = [[0u64; 256]; 3];
        for px in rgb.chunks_exact(3) {
            for c in 0..3 {
                hist[c][px[c] as usize] += 1;
            }
        }
        for (c, h) in hist.iter().enumerate() {
            for (v, &n) in h.iter().enumerate() {
                if n == 0 {
                    continue;
                }
                let x = v as f64 / 255.0;
                self.min[c] = self.min[c].min(x);
                self.max[c] = self.max[c].max(x);
                self.sum[c] += x * n as f64;
                self.sq[c] += x * x * n as f64;
            }
        }
        self.pixels += (rgb.len() / 3) as u64;
        self.frames += 1;
    }
    fn json(&self) -> Value {
        let n = self.pixels.max(1) as f64;
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        let std: Vec<f64> = (0..3)
            .map(|c| (self.sq[c] / n - mean[c] * mean[c]).max(0.0).sqrt())
            .collect();
        let img = |v: &[f64]| json!(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>());
        json!({
            "min": img(&self.min),
            "max": img(&self.max),
            "mean": img(&mean),
            "std": img(&std),
            "count": [self.frames],
        })
    }
}

fn data_path(file: u64) -> String {
    format!(
        "data/chunk-{:03}/file-{:03}.parquet",
        file / CHUNKS_SIZE,
        file % CHUNKS_SIZE
    )
}

struct Writer {
    root: PathBuf,
    file: Option<ParquetFile>,
    file_index: u64,
    file_bytes: u64,
    files: u64,
}

impl Writer {
    fn write_err(&self, path: &str, e: impl std::fmt::Display) -> ExportError {
        ExportError::Write {
            path: self.root.join(path).display().to_string(),
            reason: e.to_string(),
        }
    }
}

/// Exports `inputs` (one episode each, in order) as a LeRobot v3.0 dataset at `out`, which
/// must not exist: the dataset is written in a temporary directory beside it and renamed.
pub fn export(
    inputs: &[ExportInput],
    out: &Path,
    options: &ExportOptions,
) -> Result<ExportSummary, ExportError> {
    if inputs.is_empty() {
        return Err(ExportError::Input {
            path: out.display().to_string(),
            reason: "no recordings to export".into(),
        });
    }
    if out.exists() {
        return Err(ExportError::Write {
            path: out.display().to_string(),
            reason: "exists; a dataset is never written over".into(),
        });
    }
    let weighted = inputs[0].sample_weight.is_some();
    if inputs.iter().any(|i| i.sample_weight.is_some() != weighted) {
        return Err(ExportError::Input {
            path: out.display().to_string(),
            reason: "either every input has a sample weight or none".into(),
        });
    }
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|source| RecordingError::Io {
        path: parent.display().to_string(),
        source,
    })?;
    // Staged beside `out` (removed on failure; a killed export's leftover is removed by the next
    // write to the directory) and renamed into place only if nothing appeared meanwhile.
    let staged = fileio::StagedDir::create(out).map_err(|source| RecordingError::Io {
        path: out.display().to_string(),
        source,
    })?;
    let summary = write_dataset(inputs, staged.staged(), options, weighted)?;
    staged.commit_new().map_err(|e| ExportError::Write {
        path: out.display().to_string(),
        reason: e.to_string(),
    })?;
    tracing::info!(
        "wrote {}: {} episodes, {} frames, {} tasks, {} data files",
        out.display(),
        summary.episodes,
        summary.frames,
        summary.tasks,
        summary.data_files
    );
    Ok(summary)
}

fn write_dataset(
    inputs: &[ExportInput],
    root: &Path,
    options: &ExportOptions,
    weighted: bool,
) -> Result<ExportSummary, ExportError> {
    let mut w = Writer {
        root: root.to_path_buf(),
        file: None,
        file_index: 0,
        file_bytes: 0,
        files: 0,
    };
    let mut cameras: Option<Vec<String>> = None;
    let mut sizes: Vec<(usize, usize)> = Vec::new();
    let mut fps: Option<u32> = None;
    let mut tasks: Vec<String> = Vec::new();
    let mut image_stats: Vec<ImageStats> = Vec::new();
    let mut state_stats = Stats::new(28);
    let mut action_stats = Stats::new(14);
    let mut scalar_stats: BTreeMap<&'static str, Stats> = [
        "intervention",
        "sample_weight",
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ]
    .into_iter()
    .map(|k| (k, Stats::new(1)))
    .collect();
    let mut episodes = Table::default();
    let (mut ep_index, mut ep_tasks, mut ep_len, mut ep_chunk, mut ep_file, mut ep_from, mut ep_to) =
        (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
    let mut index: u64 = 0;
    for (e, input) in inputs.iter().enumerate() {
        let rec = Recording::open(&input.path)?;
        let path = input.path.display().to_string();
        let bad = |reason: String| ExportError::Input {
            path: path.clone(),
            reason,
        };
        // One fps and one camera set for the whole dataset.
        let hz = rec.start.action_hz;
        if hz <= 0.0 || hz.fract() != 0.0 || hz > u32::MAX as f64 {
            return Err(bad(format!(
                "action rate {hz} Hz is not a whole number of frames per second"
            )));
        }
        match fps {
            None => fps = Some(hz as u32),
            Some(f) if f as f64 != hz => {
                return Err(bad(format!(
                    "recorded at {hz} Hz, the dataset is at {f} fps"
                )))
            }
            _ => {}
        }
        match &cameras {
            None => {
                cameras = Some(rec.start.cameras.clone());
                image_stats = vec![ImageStats::new(); rec.start.cameras.len()];
            }
            Some(c) if *c != rec.start.cameras => {
                return Err(bad(format!(
                    "cameras {:?}, the dataset has {c:?}",
                    rec.start.cameras
                )))
            }
            _ => {}
        }
        let cams = rec.start.cameras.len();
        let task = if rec.start.setup.task.is_empty() {
            "unspecified".to_string()
        } else {
            rec.start.setup.task.clone()
        };
        let task_index = match tasks.iter().position(|t| *t == task) {
            Some(i) => i,
            None => {
                tasks.push(task.clone());
                tasks.len() - 1
            }
        } as i64;
        let rows: BTreeMap<u64, usize> = rec
            .steps
            .iter()
            .enumerate()
            .map(|(i, s)| (s.step, i))
            .collect();
        rec.require_frames_every_step("a LeRobot dataset")?;
        let n = rec.frame_sets.len();
        if n == 0 {
            return Err(bad("no frames".into()));
        }
        let stride = n.div_ceil(options.stats_frames.max(1)).max(1);
        let mut images: Vec<Vec<Vec<u8>>> = vec![Vec::with_capacity(n); cams];
        let mut image_paths: Vec<Vec<String>> = vec![Vec::with_capacity(n); cams];
        let (mut state, mut action) = (Vec::with_capacity(n * 28), Vec::with_capacity(n * 14));
        let mut intervention = Vec::with_capacity(n);
        let mut bytes = 0u64;
        for (k, set) in rec.encoded_frames(0..u64::MAX)?.enumerate() {
            let set = set?;
            let Some(&row) = rows.get(&set.info.step) else {
                return Err(bad(format!(
                    "frames of step {} without a /step row",
                    set.info.step
                )));
            };
            let step = &rec.steps[row];
            if step.state.len() != 28 || step.action.len() != 14 {
                return Err(bad(format!(
                    "step {}: state of {} and action of {} values (28 and 14 expected)",
                    step.step,
                    step.state.len(),
                    step.action.len()
                )));
            }
            for c in 0..cams {
                let fi = &set.info.frames[c];
                if sizes.len() == c {
                    sizes.push((fi.height, fi.width));
                }
                if sizes[c] != (fi.height, fi.width) {
                    return Err(bad(format!(
                        "step {}: camera {:?} is {}x{}, earlier frames {}x{}",
                        step.step, fi.camera, fi.width, fi.height, sizes[c].1, sizes[c].0
                    )));
                }
                let msg = decode_compressed_image(&set.messages[c])
                    .map_err(|e| bad(format!("step {}, camera {:?}: {e}", step.step, fi.camera)))?;
                if k % stride == 0 {
                    let (_, _, rgb) = decode_jpeg(&msg.data).map_err(|e| {
                        bad(format!("step {}, camera {:?}: {e}", step.step, fi.camera))
                    })?;
                    image_stats[c].add(&rgb);
                }
                bytes += msg.data.len() as u64;
                images[c].push(msg.data);
                image_paths[c].push(format!("frame-{:06}.jpg", index + k as u64));
            }
            state.extend_from_slice(&step.state);
            action.extend_from_slice(&step.action);
            state_stats.add(step.state.iter().map(|&v| v as f64));
            action_stats.add(step.action.iter().map(|&v| v as f64));
            intervention.push(match rec.kind() {
                Kind::Demonstration => 0i64,
                Kind::Segment => 1,
                Kind::Rollout => (step.authority == Authority::Operator) as i64,
            });
        }
        let frames = intervention.len();
        if frames != n {
            return Err(bad(format!("{frames} image sets for {n} /frames entries")));
        }
        let f = fps.expect("set") as f64;
        let frame_index: Vec<i64> = (0..frames as i64).collect();
        let timestamp: Vec<f32> = (0..frames).map(|i| (i as f64 / f) as f32).collect();
        let global: Vec<i64> = (index as i64..(index + frames as u64) as i64).collect();
        let weight: Vec<f64> = (0..frames as u64)
            .map(|i| match (input.sample_weight, input.valid_examples) {
                (Some(_), Some(valid)) if i >= valid => 0.0,
                (Some(w), _) => w,
                (None, _) => 0.0,
            })
            .collect();
        for i in 0..frames {
            let s = &mut scalar_stats;
            s.get_mut("intervention")
                .unwrap()
                .add([intervention[i] as f64]);
            s.get_mut("timestamp").unwrap().add([timestamp[i] as f64]);
            s.get_mut("frame_index").unwrap().add([i as f64]);
            s.get_mut("episode_index").unwrap().add([e as f64]);
            s.get_mut("index").unwrap().add([global[i] as f64]);
            s.get_mut("task_index").unwrap().add([task_index as f64]);
            s.get_mut("sample_weight").unwrap().add([weight[i]]);
        }
        let mut table = Table::default();
        let names = cameras.as_ref().expect("set").clone();
        for (c, name) in names.iter().enumerate() {
            table.push(
                &format!("observation.images.{name}"),
                Column::Image {
                    bytes: std::mem::take(&mut images[c]),
                    paths: std::mem::take(&mut image_paths[c]),
                },
            );
        }
        table.push(
            "observation.state",
            Column::F32List {
                width: 28,
                values: state,
            },
        );
        table.push(
            "action",
            Column::F32List {
                width: 14,
                values: action,
            },
        );
        table.push("intervention", Column::I64(intervention));
        if weighted {
            table.push("sample_weight", Column::F64(weight));
        }
        table.push("timestamp", Column::F32(timestamp));
        table.push("frame_index", Column::I64(frame_index));
        table.push("episode_index", Column::I64(vec![e as i64; frames]));
        table.push("index", Column::I64(global));
        table.push("task_index", Column::I64(vec![task_index; frames]));
        if w.file.is_none() {
            let rel = data_path(w.file_index);
            let p = root.join(&rel);
            std::fs::create_dir_all(p.parent().expect("has a parent"))
                .map_err(|e| w.write_err(&rel, e))?;
            w.file =
                Some(ParquetFile::create(&p, &table, vec![]).map_err(|e| w.write_err(&rel, e))?);
            w.files += 1;
        }
        let rel = data_path(w.file_index);
        w.file
            .as_mut()
            .expect("open")
            .write(&table)
            .map_err(|e| w.write_err(&rel, e))?;
        ep_index.push(e as i64);
        ep_tasks.push(vec![task.clone()]);
        ep_len.push(frames as i64);
        ep_chunk.push((w.file_index / CHUNKS_SIZE) as i64);
        ep_file.push((w.file_index % CHUNKS_SIZE) as i64);
        ep_from.push(index as i64);
        ep_to.push((index + frames as u64) as i64);
        index += frames as u64;
        w.file_bytes += bytes + frames as u64 * 300;
        if w.file_bytes > options.data_file_mb << 20 {
            w.file
                .take()
                .expect("open")
                .finish()
                .map_err(|e| w.write_err(&rel, e))?;
            w.file_index += 1;
            w.file_bytes = 0;
        }
    }
    if let Some(f) = w.file.take() {
        let rel = data_path(w.file_index);
        f.finish().map_err(|e| w.write_err(&rel, e))?;
    }
    let n_eps = ep_index.len();
    episodes.push("episode_index", Column::I64(ep_index));
    episodes.push("tasks", Column::StrList(ep_tasks));
    episodes.push("length", Column::I64(ep_len));
    episodes.push("data/chunk_index", Column::I64(ep_chunk));
    episodes.push("data/file_index", Column::I64(ep_file));
    episodes.push("dataset_from_index", Column::I64(ep_from));
    episodes.push("dataset_to_index", Column::I64(ep_to));
    episodes.push("meta/episodes/chunk_index", Column::I64(vec![0; n_eps]));
    episodes.push("meta/episodes/file_index", Column::I64(vec![0; n_eps]));
    let rel = "meta/episodes/chunk-000/file-000.parquet";
    std::fs::create_dir_all(root.join("meta/episodes/chunk-000"))
        .map_err(|e| w.write_err(rel, e))?;
    let mut f =
        ParquetFile::create(&root.join(rel), &episodes, vec![]).map_err(|e| w.write_err(rel, e))?;
    f.write(&episodes).map_err(|e| w.write_err(rel, e))?;
    f.finish().map_err(|e| w.write_err(rel, e))?;

    // Tasks: pandas reads the string column back as the index (`tasks.iloc[i].name`).
    let mut t = Table::default();
    t.push("task_index", Column::I64((0..tasks.len() as i64).collect()));
    t.push("__index_level_0__", Column::Str(tasks.clone()));
    let pandas = json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "autointervene", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0"
    });
    let rel = "meta/tasks.parquet";
    let mut f = ParquetFile::create(
        &root.join(rel),
        &t,
        vec![("pandas".into(), pandas.to_string())],
    )
    .map_err(|e| w.write_err(rel, e))?;
    f.write(&t).map_err(|e| w.write_err(rel, e))?;
    f.finish().map_err(|e| w.write_err(rel, e))?;

    // info.json and stats.json.
    let cameras = cameras.expect("at least one input");
    let mut features = serde_json::Map::new();
    let mut stats = serde_json::Map::new();
    for (c, name) in cameras.iter().enumerate() {
        let key = format!("observation.images.{name}");
        features.insert(
            key.clone(),
            json!({"dtype": "image", "shape": [sizes[c].0, sizes[c].1, 3],
                   "names": ["height", "width", "channels"]}),
        );
        stats.insert(key, image_stats[c].json());
    }
    features.insert(
        "observation.state".into(),
        json!({"dtype": "float32", "shape": [28], "names": null}),
    );
    stats.insert("observation.state".into(), state_stats.json(false, false));
    features.insert(
        "action".into(),
        json!({"dtype": "float32", "shape": [14], "names": null}),
    );
    stats.insert("action".into(), action_stats.json(false, false));
    let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
    let mut keys = vec![("intervention", "int64")];
    if weighted {
        keys.push(("sample_weight", "float64"));
    }
    keys.extend([
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ]);
    for (k, dtype) in keys {
        features.insert(k.into(), scalar(dtype));
        stats.insert(k.into(), scalar_stats[k].json(false, dtype == "int64"));
    }
    let info = json!({
        "codebase_version": "v3.0",
        "robot_type": options.robot_type,
        "total_episodes": n_eps,
        "total_frames": index,
        "total_tasks": tasks.len(),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": options.data_file_mb,
        "video_files_size_in_mb": 200,
        "fps": fps.expect("set"),
        "splits": {"train": format!("0:{n_eps}")},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": null,
        "features": features,
    });
    for (rel, v) in [
        ("meta/info.json", info),
        ("meta/stats.json", Value::Object(stats)),
    ] {
        let mut bytes = serde_json::to_vec_pretty(&v).expect("serialises");
        bytes.push(b'\n');
        std::fs::write(root.join(rel), bytes).map_err(|e| w.write_err(rel, e))?;
    }
    Ok(ExportSummary {
        episodes: n_eps as u64,
        frames: index,
        tasks: tasks.len() as u64,
        data_files: w.files,
    })
}
