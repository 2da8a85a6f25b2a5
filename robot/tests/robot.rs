//! Integration tests of the `robot` crate: one binary, shared helpers in `fixtures`.

mod robot {
    pub mod candump_replay;
    pub mod conformance;
    pub mod fixtures;
    pub mod protocol_props;
    // Joint loops there index several per-joint arrays at once.
    #[allow(clippy::needless_range_loop)]
    pub mod rig;
}
