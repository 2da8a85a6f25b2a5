//! The AutoIntervene deployment runtime (issue 9): the only place where `engine`,
//! `policy_adapters` and `robot` meet.
//!
//! * [`record`]: what the loop records, and the [`record::RecordSink`] seam;
//! * [`recording`]: recordings as MCAP files (writer and reader).

#![warn(missing_docs)]

pub mod adapt;
pub mod record;
pub mod recording;
pub mod segments;
