//! Every rejection code a stage writes (the `code` column of the `rejections` tables), with
//! the stages that write it and the cause. The table in docs/schemas.md is this list (a test checks
//! it, and that every code is used by a stage's source).

/// Defines [`RejectionCode`] and [`REJECTION_CODES`] from one list, so that the enum and its
/// strings cannot drift apart.
macro_rules! rejection_codes {
    ($($variant:ident = $code:literal, $stages:literal, $cause:literal;)*) => {
        /// Why a stage rejected an item (the `code` column of its `rejections` table).
        #[derive(Clone, Copy, Debug, PartialEq, Eq)]
        pub enum RejectionCode {
            $($variant,)*
        }

        impl RejectionCode {
            /// The stable string written to the `code` column.
            pub fn as_str(self) -> &'static str {
                match self {
                    $(RejectionCode::$variant => $code,)*
                }
            }
        }

        /// (code, stages, cause), in [`RejectionCode`] order.
        pub const REJECTION_CODES: &[(&str, &str, &str)] = &[$(($code, $stages, $cause),)*];
    };
}

impl From<RejectionCode> for String {
    fn from(code: RejectionCode) -> String {
        code.as_str().to_string()
    }
}

impl PartialEq<RejectionCode> for String {
    fn eq(&self, code: &RejectionCode) -> bool {
        self == code.as_str()
    }
}

rejection_codes! {
    ChecksumMismatch = "checksum_mismatch", "ingest", "the tar's SHA-256 differs from `SHA256SUMS` / the release manifest: every identity of that tar";
    TruncatedTar = "truncated_tar", "ingest", "the tar breaks before or inside the sample";
    CorruptImage = "corrupt_image", "ingest", "an image that does not decode, or a JPEG cut short";
    OversizedImage = "oversized_image", "ingest", "an image whose header declares more than 4096 x 4096 pixels (not decoded: a compressed image can inflate a thousandfold)";
    UnreadableImage = "unreadable_image", "ingest", "an image file or member that cannot be read";
    UnsupportedImage = "unsupported_image", "ingest", "an image neither JPEG nor PNG";
    MissingExpression = "missing_expression", "ingest", "no image for a vocabulary expression";
    MissingMember = "missing_member", "ingest", "the sample's JSON lists a member the tar lacks";
    UnknownExpression = "unknown_expression", "ingest", "an image of an expression outside `vocabulary.expressions` (ignored; the identity stays)";
    DuplicateMember = "duplicate_member", "ingest", "a member name twice in one sample";
    DuplicateSample = "duplicate_sample", "ingest", "a sample key again after other samples";
    DuplicateIdentity = "duplicate_identity", "ingest", "an identity already ingested from another sample";
    DuplicateImage = "duplicate_image", "ingest", "a second image for one expression (folder layout)";
    KeyContainsDot = "key_contains_dot", "ingest", "a sample key with a `.` (WebDataset splits names at the first dot)";
    MissingJson = "missing_json", "ingest", "a sample without its `<key>.json`";
    BadSampleJson = "bad_sample_json", "ingest", "a sample JSON that does not parse";
    JsonMismatch = "json_mismatch", "ingest", "the sample JSON disagrees with the tar's members or key";
    MetadataMismatch = "metadata_mismatch", "ingest", "`webdataset_samples.jsonl` disagrees with the shard (identity, shard, count), or does not list the sample";
    MissingSample = "missing_sample", "ingest", "listed in `webdataset_samples.jsonl` but absent from its shard";
    UnsafeName = "unsafe_name", "ingest, import", "an identity that is not a safe name (ASCII letters, digits, `_-.`, starting alphanumeric, at most 128 bytes), or a mesh path that would leave `import.root`";
    MissingMesh = "missing_mesh", "import, register, evaluate", "no mesh file (import) or no aligned / predicted mesh for an expression";
    UnreadableMesh = "unreadable_mesh", "import", "a mesh file that cannot be read";
    InvalidMesh = "invalid_mesh", "import", "a mesh that does not parse or validate (not a GLB / glTF, empty, non-finite vertex, index out of range, zero area, ...)";
    TooFewTriangles = "too_few_triangles", "import", "fewer triangles than `import.min_triangles`";
    AnnotatorReject = "annotator_reject", "filter", "the annotators' votes reject the item under `filter.policy`";
    BadAnnotation = "bad_annotation", "filter", "an annotation row with a missing field, an unknown verdict or target, or a non-integer time (file and line named)";
    IncompleteIdentity = "incomplete_identity", "filter", "the identity lost an expression (always for the neutral; any with `filter.require_complete`)";
    MissingNeutral = "missing_neutral", "align, register, evaluate", "no mesh for the neutral expression";
    CorruptMeshRow = "corrupt_mesh_row", "align, segment", "a stored mesh that does not decode";
    RenderError = "render_error", "align, evaluate", "Embree could not build the scene or render";
    ExtentMismatch = "extent_mismatch", "align", "an expression's bounding-box diagonal outside `align.max_extent_ratio` of the neutral's";
    AlignmentFailed = "alignment_failed", "align, evaluate", "ICP kept fewer than `align.min_kept_pairs` correspondences (align); a method's neutral could not be aligned to the target's (evaluate)";
    MissingMask = "missing_mask", "segment", "no mask file for a render (`segment.provider=files`)";
    BadMask = "bad_mask", "segment", "a mask of the wrong size or format";
    SegmenterFailed = "segmenter_failed", "segment", "the segmenter command failed";
    SegmenterWroteNothing = "segmenter_wrote_nothing", "segment", "the segmenter command wrote no mask";
    EmptyVoxels = "empty_voxels", "voxelize", "the mesh occupies no voxel of the grid";
    MissingLatent = "missing_latent", "voxelize", "no TRELLIS latent file (`voxelize.features=latent`)";
    BadLatent = "bad_latent", "voxelize", "a latent file with the wrong dtype, shape or coordinates";
    UnknownMethod = "unknown_method", "register", "an imported method without `register.imported` pattern";
    MissingVoxels = "missing_voxels", "register", "no voxel tokens for an expression (`reghead`)";
    BadConfig = "bad_config", "register", "the config cannot apply to this identity (e.g. feature channels the voxels lack)";
    LpipsFailed = "lpips_failed", "evaluate", "LPIPS failed on a frame";
}

/// docs/schemas.md's table of [`REJECTION_CODES`].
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
        include_str!("release/mod.rs"),
        include_str!("release/webdataset.rs"),
        include_str!("import.rs"),
        include_str!("filter/mod.rs"),
        include_str!("filter/annotations.rs"),
        include_str!("align.rs"),
        include_str!("segment.rs"),
        include_str!("voxelize/mod.rs"),
        include_str!("voxelize/latent.rs"),
        include_str!("register/mod.rs"),
        include_str!("register/anchors.rs"),
        include_str!("register/blendshapes.rs"),
        include_str!("register/config.rs"),
        include_str!("register/imported.rs"),
        include_str!("register/inputs.rs"),
        include_str!("register/schema.rs"),
        include_str!("register/truth.rs"),
        include_str!("evaluate/mod.rs"),
        include_str!("evaluate/alignment.rs"),
        include_str!("evaluate/amplitude.rs"),
        include_str!("evaluate/config.rs"),
        include_str!("evaluate/inputs.rs"),
        include_str!("evaluate/regions.rs"),
        include_str!("evaluate/renders.rs"),
        include_str!("evaluate/schema.rs"),
        include_str!("evaluate/views.rs"),
    ];

    #[test]
    fn the_readme_lists_every_code_and_every_code_is_used() {
        let readme = include_str!("../../docs/schemas.md");
        assert!(
            readme.contains(&markdown_table()),
            "docs/schemas.md's rejection-code table differs from REJECTION_CODES; paste:\n{}",
            markdown_table()
        );
        // Every code is written through the enum: no stage spells one as a string.
        for (code, _, _) in REJECTION_CODES {
            let literal = format!("\"{code}\"");
            assert!(
                !SOURCES.iter().any(|s| s.contains(&literal)),
                "a stage writes `{code}` as a string literal: use RejectionCode"
            );
        }
        let variants = include_str!("rejection_codes.rs");
        let variants = &variants[variants.find("rejection_codes! {").unwrap()..];
        for line in variants.lines().skip(1).take_while(|l| l.starts_with("    ")) {
            let variant = line.trim().split(' ').next().unwrap();
            let used = format!("Code::{variant}");
            assert!(SOURCES.iter().any(|s| s.contains(&used)), "`{variant}` is listed but no stage writes it");
        }
        let mut codes: Vec<&str> = REJECTION_CODES.iter().map(|c| c.0).collect();
        codes.sort();
        codes.dedup();
        assert_eq!(codes.len(), REJECTION_CODES.len(), "a code listed twice");
    }
}
