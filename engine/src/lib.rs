//! AutoIntervene engine: the visual-action memory, retrieval backends, scoring, phase-local
//! windows, the handoff monitor and calibration (`../shared/SPEC.md` sections 1-8).
