//! Policy adapters: a deployed policy turns an observation into per-view embeddings and an
//! action chunk. See issue 4 and `ARCHITECTURE.md`.
