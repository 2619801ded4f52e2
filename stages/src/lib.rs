//! The stages of the RegHead DAG, one file each, in DAG order.
//!
//! | stage    | file        | reads                 | writes                              |
//! |----------|-------------|-----------------------|-------------------------------------|
//! | `ingest` | `ingest.rs` | the release (tar/folder) | one row per identity x expression |
//! | `catalog` (global) | `catalog.rs` | every `ingest` shard | one row per identity |
//!
//! `release.rs` knows the release's on-disk layouts (WebDataset shards, folders).

pub mod catalog;
pub mod ingest;
pub mod release;

use rhpipe_engine::Registry;

/// Every stage, in dependency order.
pub fn registry() -> Registry {
    let mut registry = Registry::new();
    registry.register(ingest::Ingest::default()).register(catalog::Catalog);
    registry
}
