//! Exports of recordings for training: [`lerobot`], a LeRobot dataset (format v3.0).

pub mod lerobot;
mod parquet;
