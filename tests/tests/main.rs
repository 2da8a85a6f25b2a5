//! Cross-crate integration tests: one binary, with shared fixtures.
