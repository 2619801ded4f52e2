//! Every rejection code a stage writes (the `code` column of the `rejections` tables), with
//! the stages that write it and the cause. The README's table is this list (a test checks
//! it, and that every code is used by a stage's source).

/// (code, stages, cause).
pub const REJECTION_CODES: &[(&str, &str, &str)] = &[
    ("checksum_mismatch", "ingest", "the tar's SHA-256 differs from `SHA256SUMS` / the release manifest: every identity of that tar"),
    ("truncated_tar", "ingest", "the tar breaks before or inside the sample"),
    ("corrupt_image", "ingest", "an image that does not decode, or a JPEG cut short"),
    ("unreadable_image", "ingest", "an image file or member that cannot be read"),
    ("unsupported_image", "ingest", "an image neither JPEG nor PNG"),
    ("missing_expression", "ingest", "no image for a vocabulary expression"),
    ("missing_member", "ingest", "the sample's JSON lists a member the tar lacks"),
    ("unknown_expression", "ingest", "an image of an expression outside `vocabulary.expressions` (ignored; the identity stays)"),
    ("duplicate_member", "ingest", "a member name twice in one sample"),
    ("duplicate_sample", "ingest", "a sample key again after other samples"),
    ("duplicate_identity", "ingest", "an identity already ingested from another sample"),
    ("duplicate_image", "ingest", "a second image for one expression (folder layout)"),
    ("key_contains_dot", "ingest", "a sample key with a `.` (WebDataset splits names at the first dot)"),
    ("missing_json", "ingest", "a sample without its `<key>.json`"),
    ("bad_sample_json", "ingest", "a sample JSON that does not parse"),
    ("json_mismatch", "ingest", "the sample JSON disagrees with the tar's members or key"),
    ("metadata_mismatch", "ingest", "`webdataset_samples.jsonl` disagrees with the shard (identity, shard, count), or does not list the sample"),
    ("missing_sample", "ingest", "listed in `webdataset_samples.jsonl` but absent from its shard"),
    ("unsafe_name", "ingest, import", "an identity that is not a safe name (ASCII letters, digits, `_-.`, starting alphanumeric, at most 128 bytes), or a mesh path that would leave `import.root`"),
    ("missing_mesh", "import, register, evaluate", "no mesh file (import) or no aligned / predicted mesh for an expression"),
    ("unreadable_mesh", "import", "a mesh file that cannot be read"),
    ("invalid_mesh", "import", "a mesh that does not parse or validate (not a GLB / glTF, empty, non-finite vertex, index out of range, zero area, ...)"),
    ("too_few_triangles", "import", "fewer triangles than `import.min_triangles`"),
    ("annotator_reject", "filter", "the annotators' votes reject the item under `filter.policy`"),
    ("bad_annotation", "filter", "an annotation row with a missing field, an unknown verdict or target, or a non-integer time (file and line named)"),
    ("incomplete_identity", "filter", "the identity lost an expression (always for the neutral; any with `filter.require_complete`)"),
    ("missing_neutral", "align, register, evaluate", "no mesh for the neutral expression"),
    ("corrupt_mesh_row", "align, segment", "a stored mesh that does not decode"),
    ("render_error", "align, evaluate", "Embree could not build the scene or render"),
    ("extent_mismatch", "align", "an expression's bounding-box diagonal outside `align.max_extent_ratio` of the neutral's"),
    ("alignment_failed", "align, evaluate", "ICP kept fewer than `align.min_kept_pairs` correspondences (align); a method's neutral could not be aligned to the target's (evaluate)"),
    ("missing_mask", "segment", "no mask file for a render (`segment.provider=files`)"),
    ("bad_mask", "segment", "a mask of the wrong size or format"),
    ("segmenter_failed", "segment", "the segmenter command failed"),
    ("segmenter_wrote_nothing", "segment", "the segmenter command wrote no mask"),
    ("empty_voxels", "voxelize", "the mesh occupies no voxel of the grid"),
    ("missing_latent", "voxelize", "no TRELLIS latent file (`voxelize.features=latent`)"),
    ("bad_latent", "voxelize", "a latent file with the wrong dtype, shape or coordinates"),
    ("unknown_method", "register", "an imported method without `register.imported` pattern"),
    ("missing_voxels", "register", "no voxel tokens for an expression (`reghead`)"),
    ("bad_config", "register", "the config cannot apply to this identity (e.g. feature channels the voxels lack)"),
    ("lpips_failed", "evaluate", "LPIPS failed on a frame"),
];

/// The README's table of [`REJECTION_CODES`].
pub fn markdown_table() -> String {
    let mut out = String::from("| code | stage | cause |\n|---|---|---|\n");
    for (code, stages, cause) in REJECTION_CODES {
        out.push_str(&format!("| `{code}` | {stages} | {cause} |\n"));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const SOURCES: &[&str] = &[
        include_str!("ingest.rs"),
        include_str!("release.rs"),
        include_str!("import.rs"),
        include_str!("filter.rs"),
        include_str!("align.rs"),
        include_str!("segment.rs"),
        include_str!("voxelize.rs"),
        include_str!("register.rs"),
        include_str!("evaluate.rs"),
    ];

    #[test]
    fn the_readme_lists_every_code_and_every_code_is_used() {
        let readme = include_str!("../../README.md");
        assert!(readme.contains(&markdown_table()), "README.md's rejection-code table differs from REJECTION_CODES; paste:\n{}", markdown_table());
        for (code, _, _) in REJECTION_CODES {
            let literal = format!("\"{code}\"");
            assert!(SOURCES.iter().any(|s| s.contains(&literal)), "`{code}` is listed but no stage writes it");
        }
        let mut codes: Vec<&str> = REJECTION_CODES.iter().map(|c| c.0).collect();
        codes.sort();
        codes.dedup();
        assert_eq!(codes.len(), REJECTION_CODES.len(), "a code listed twice");
    }
}
