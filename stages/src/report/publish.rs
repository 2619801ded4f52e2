//! Writing the report's files (the output table's rows) under `report.out`.

use super::*;

/// Why the report's files could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    #[error(transparent)]
    Table(#[from] table::TableError),
    #[error("a report file's path: {0}")]
    Path(#[from] rhpipe_engine::names::NameError),
    #[error("{}: {source}", dir.display())]
    Folder { dir: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Write(#[from] rhpipe_engine::EngineError),
}

/// Writes the report's files under `out` (each atomically); returns the index path.
pub fn publish(output: &[RecordBatch], out: &Path) -> Result<PathBuf, PublishError> {
    for file in ReportFile::read(output)? {
        // Paths hold identities (`sheets/<identity>.png`): never let one leave `out`.
        let path = rhpipe_engine::names::join_under(out, file.path)?;
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|source| PublishError::Folder { dir: dir.to_path_buf(), source })?;
        }
        if std::fs::read(&path).ok().as_deref() != Some(file.bytes) {
            rhpipe_engine::store::write_atomic(&path, file.bytes)?;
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
        let batch = |path: &str| ReportFile::write(&[ReportFile { path, bytes: b"x" }]).unwrap();
        assert!(publish(&[batch("sheets/id000.png")], &out).is_ok());
        assert!(out.join("sheets/id000.png").is_file());
        let err = publish(&[batch("sheets/../../../evil003.png")], &out).unwrap_err().to_string();
        assert!(err.contains("would leave"), "{err}");
        assert!(!dir.path().join("evil003.png").exists() && !dir.path().parent().unwrap().join("evil003.png").exists());
    }
}
