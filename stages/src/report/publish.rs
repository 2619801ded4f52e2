//! Writing the report's files (the output table's rows) under `report.out`.

use super::*;

/// Writes the report's files under `out` (each atomically); returns the index path.
pub fn publish(output: &[RecordBatch], out: &Path) -> Result<PathBuf, String> {
    for b in output {
        let paths = column::<StringArray>(b, "path").map_err(|e| e.to_string())?;
        let bytes = column::<BinaryArray>(b, "bytes").map_err(|e| e.to_string())?;
        for i in 0..b.num_rows() {
            // Paths hold identities (`sheets/<identity>.png`): never let one leave `out`.
            let path = rhpipe_engine::names::join_under(out, paths.value(i))?;
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
            }
            if std::fs::read(&path).ok().as_deref() != Some(bytes.value(i)) {
                rhpipe_engine::store::write_atomic(&path, bytes.value(i)).map_err(|e| e.to_string())?;
            }
        }
    }
    Ok(out.join("index.html"))
}

#[cfg(test)]
mod publish_tests {
    use super::*;

    #[test]
    fn a_report_path_never_leaves_the_output_folder() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("report");
        let batch = |path: &str| {
            let columns: Vec<ArrayRef> = vec![
                table::strings(std::iter::once(Some(path))),
                table::binaries(std::iter::once(Some(b"x".as_slice()))).unwrap(),
            ];
            table::batch(output_schema(), columns).unwrap()
        };
        assert!(publish(&[batch("sheets/id000.png")], &out).is_ok());
        assert!(out.join("sheets/id000.png").is_file());
        let err = publish(&[batch("sheets/../../../evil003.png")], &out).unwrap_err();
        assert!(err.contains("would leave"), "{err}");
        assert!(!dir.path().join("evil003.png").exists() && !dir.path().parent().unwrap().join("evil003.png").exists());
    }
}
