//! The stages of the RegHead DAG, one file each, in DAG order.
//!
//! | stage    | file        | reads                 | writes                              |
//! |----------|-------------|-----------------------|-------------------------------------|
//! | `ingest` | `ingest.rs` | the release (tar/folder) | one row per identity x expression |
//! | `catalog` (global) | `catalog.rs` | every `ingest` shard | one row per identity |
//! | `import` | `import.rs` | `ingest` items + mesh files | one row per identity x expression, with the mesh |
//! | `filter` | `filter/` (`annotations.rs`: the annotation files) | `import` items + annotation files | the items annotators accept |
//! | `align`  | `align.rs`  | `filter` items, `import` meshes | canonical-frame meshes and their transforms |
//! | `segment` | `segment.rs` | `align` meshes | eye/mouth masks from the 15 near-frontal views |
//! | `voxelize` | `voxelize/` (`latent.rs`: the `.npy` / `.npz` latents) | `segment` masks, `align` meshes | 64^3 voxel tokens: features + unprojected segmentation |
//! | `register` | `register.rs` | `voxelize` tokens, `align` meshes | per method, every expression as the neutral deformed (blendshapes) |
//! | `evaluate` | `evaluate.rs` | `register` predictions, `align` targets, `voxelize` regions | the metrics per view and their means |
//! | `report` (global) | `report.rs` | every `evaluate` and `register` shard | the metric tables (Markdown, CSV, LaTeX), contact sheets, `index.html` |
//!
//! `release/` knows the release's on-disk layouts (folders; `webdataset.rs`: tar shards);
//! `table/` declares a stage's table in one row type (`table_row!`: schema, reader, writer); `mesh_rows.rs` finds an upstream
//! row's mesh, held or streamed from the cache.

pub mod align;
pub mod catalog;
pub mod evaluate;
pub mod filter;
pub mod import;
pub mod ingest;
pub mod mesh_rows;
pub mod register;
pub mod rejection_codes;
pub mod release;
pub mod report;
pub mod segment;
pub mod table;
pub mod train;
pub mod voxelize;

use rhpipe_engine::Registry;

/// Every stage, in dependency order, and the release's vocabulary as the default.
pub fn registry() -> Registry {
    let mut registry = Registry::new();
    registry
        .with_vocabulary(release::vocabulary())
        .register(ingest::Ingest::default())
        .register(catalog::Catalog)
        .register(import::Import)
        .register(filter::Filter)
        .register(align::Align)
        .register(segment::Segment)
        .register(voxelize::Voxelize)
        .register(train::Train)
        .register(register::Register)
        .register(evaluate::Evaluate)
        .register(report::Report);
    registry
}
