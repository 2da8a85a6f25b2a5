//! WGSL compute kernels for the GPU retrieval backend, one file per kernel under `wgsl/`.
//!
//! This crate holds shader sources only; `engine`'s GPU backend compiles them with wgpu.
//! Keeping them in a crate of their own lets a shader change rebuild just what includes it.
