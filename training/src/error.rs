//! Why a training run failed. Every message names the file or the setting at fault.

/// A training failure.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A recording could not be read.
    #[error(transparent)]
    Recording(#[from] runtime::recording::RecordingError),
    /// The manifest could not be read.
    #[error(transparent)]
    Manifest(#[from] runtime::adapt::AdaptError),
    /// The data do not make a training set.
    #[error("{0}")]
    Data(String),
    /// Bad options (or an `--init` package that does not fit them).
    #[error("{0}")]
    Options(String),
    /// Filesystem trouble.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The Python trainer failed.
    #[error("the trainer ({python}) failed: {reason}")]
    Python {
        /// The interpreter.
        python: String,
        /// Exit status or message, and the end of its stderr.
        reason: String,
    },
    /// The package written does not load or propose through the adapter.
    #[error("the trained package fails validation: {0}")]
    Validation(#[from] policy_adapters::PolicyError),
}

/// An [`TrainError::Io`] for `path`.
pub fn io(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.display().to_string(),
        source,
    }
}
