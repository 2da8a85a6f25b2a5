//! Cross-crate integration tests: one binary, with shared fixtures.

mod fixtures;
mod spec_reference;
