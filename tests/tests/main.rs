//! Cross-crate integration tests: one binary, with shared fixtures.

mod fixtures;
mod module_graph;
mod spec_reference;
