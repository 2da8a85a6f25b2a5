//! Robot IO for AgileX PiPER arms. See issue 5 and `ARCHITECTURE.md`.
