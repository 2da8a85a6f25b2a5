//! The AutoIntervene deployment runtime (issue 9): the only place where `engine`,
//! `policy_adapters` and `robot` meet.
//!
//! * [`episode`]: the intervention loop ([`episode::Loop`]), one episode at a time;
//! * [`identity`]: content hashes of the deployed policy and memory;
//! * [`metrics`]: success rates with Wilson intervals;
//! * [`handoff`]: cut-in / cut-out recall and precision and false triggers from ground truth;
//! * [`inference`]: the worker thread that owns the policy adapter and the monitor;
//! * [`recorder`]: the recorder thread in front of a [`record::RecordSink`];
//! * [`record`]: what the loop records;
//! * [`recording`]: recordings as MCAP files (writer and reader);
//! * [`config`]: the `[runtime]` table beside the engine's;
//! * [`status`]: the live status line;
//! * [`testkit`]: a bench rig (simulated firmware arms, rendered cameras, a scripted policy) for
//!   tests, benchmarks and dry runs;
//! * [`timing`]: the loop's command-stream timing on real time (`autointervene bench --loop-timing`).

#![warn(missing_docs)]

pub mod adapt;
pub mod config;
pub mod episode;
pub mod export;
pub mod handoff;
pub mod identity;
pub mod inference;
pub mod metrics;
pub mod record;
pub mod recorder;
pub mod recording;
pub mod segments;
pub mod status;
pub mod testkit;
pub mod timing;
