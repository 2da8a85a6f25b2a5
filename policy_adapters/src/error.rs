//! Errors of the policy adapters. Every variant names the file, network or tensor at fault, so
//! that a researcher holding a broken package can fix it from the message alone.

use std::path::PathBuf;

/// Everything that can go wrong while loading a policy package or proposing a chunk.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// A file could not be read or written.
    #[error("cannot {action} {path}")]
    Io {
        /// `read` or `write`.
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        #[source]
        source: std::io::Error,
    },
    /// `policy.toml` is not valid TOML, or does not match the package schema.
    #[error("{path}: {message}")]
    PackageSyntax {
        /// The `policy.toml` file.
        path: PathBuf,
        /// The parser's message, with line and column.
        message: String,
    },
    /// A field of `policy.toml` holds a value the package format does not allow.
    #[error("{path}: `{field}`: {reason}")]
    InvalidField {
        /// The `policy.toml` file.
        path: PathBuf,
        /// Dotted path of the field, e.g. `observation.image.std`.
        field: String,
        /// What is wrong and what is allowed.
        reason: String,
    },
    /// `head = "..."` names no head this build knows.
    #[error("{path}: unknown head `{head}` (known heads: {known})")]
    UnknownHead {
        /// The `policy.toml` file.
        path: PathBuf,
        /// The name found.
        head: String,
        /// The names this build knows, comma separated.
        known: String,
    },
    /// The head needs a network that `[networks]` does not define, or `[networks]` defines one
    /// the head does not use.
    #[error("{path}: head `{head}` {problem} network `{network}` ({context})")]
    NetworkSet {
        /// The `policy.toml` file.
        path: PathBuf,
        /// The head.
        head: String,
        /// `needs` or `does not use`.
        problem: &'static str,
        /// The network's name.
        network: String,
        /// The networks the package defines, or the head uses.
        context: String,
    },
    /// A model file named by the package does not exist.
    #[error("network `{network}`: model file {path} for runtime `{runtime}` does not exist")]
    MissingModelFile {
        /// The network.
        network: String,
        /// The runtime the file is for.
        runtime: &'static str,
        /// The path, resolved against the package directory.
        path: PathBuf,
    },
    /// The requested runtime cannot run here (not compiled in, or its library is missing).
    #[error("runtime `{runtime}` is unavailable: {reason}")]
    RuntimeUnavailable {
        /// The runtime.
        runtime: &'static str,
        /// Why, and how to fix it.
        reason: String,
    },
    /// The runtime failed (model load, device selection, or a forward pass).
    #[error("network `{network}` ({runtime}): {message}")]
    Runtime {
        /// The runtime.
        runtime: &'static str,
        /// The network.
        network: String,
        /// The runtime's own message.
        message: String,
    },
    /// A tensor name bound in `policy.toml` is not an input or output of the model.
    #[error("network `{network}`: the model has no {direction} named `{tensor}` (its {direction}s: {available})")]
    TensorName {
        /// The network.
        network: String,
        /// `input` or `output`.
        direction: &'static str,
        /// The name looked for.
        tensor: String,
        /// The names the model has, comma separated.
        available: String,
    },
    /// A tensor's element type differs from what the head feeds or reads.
    #[error("network `{network}`: {direction} `{tensor}` has element type {found}, the head needs {expected}")]
    TensorType {
        /// The network.
        network: String,
        /// `input` or `output`.
        direction: &'static str,
        /// The tensor.
        tensor: String,
        /// The element type the head needs.
        expected: String,
        /// The element type the model declares.
        found: String,
    },
    /// A tensor's shape differs from what the package's dimensions imply.
    #[error("network `{network}`: {direction} `{tensor}` has shape {found}, expected {expected}")]
    TensorShape {
        /// The network.
        network: String,
        /// `input` or `output`.
        direction: &'static str,
        /// The tensor.
        tensor: String,
        /// The shape implied by `policy.toml`.
        expected: String,
        /// The shape the model declares or returned.
        found: String,
    },
    /// A network returned NaN or infinity.
    #[error("network `{network}`: output `{tensor}` holds a non-finite value ({value}) at flat index {index}")]
    NonFiniteOutput {
        /// The network.
        network: String,
        /// The output tensor.
        tensor: String,
        /// Flat index of the first bad element.
        index: usize,
        /// The value found.
        value: f32,
    },
    /// The observation does not fit the package.
    #[error("observation: {reason}")]
    Observation {
        /// What is wrong.
        reason: String,
    },
    /// A safetensors file (observation or proposal) is malformed or misses a tensor.
    #[error("{path}: {reason}")]
    TensorFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// Shorthand for results of this crate.
pub type Result<T, E = PolicyError> = std::result::Result<T, E>;
