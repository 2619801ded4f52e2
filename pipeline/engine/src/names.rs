//! Names that become parts of paths.
//!
//! Identities (and expressions) come from downloaded data — a sample's JSON, a folder name —
//! and end up in file names: `import.root/<identity>/<expression>.glb`,
//! `report.out/sheets/<identity>.png`, `export/<identity>.glb`. A name like
//! `../../../evil003` would read and write outside those roots, so ingestion accepts only
//! *safe names* (rejection code `unsafe_name` otherwise), and every path built from one is
//! checked again with [`join_under`] where it is used.
//!
//! A safe name is 1 to [`MAX_NAME_BYTES`] bytes of ASCII letters, digits, `_`, `-` and `.`,
//! starting with a letter or a digit (so never `.`, `..`, a hidden file or an option).

use std::path::{Component, Path, PathBuf};

pub const MAX_NAME_BYTES: usize = 128;

/// Why a name is not safe, or a relative path would leave its root.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NameError {
    #[error("the name is empty")]
    Empty,
    #[error("{name:?} is {} bytes long (at most {MAX_NAME_BYTES})", name.len())]
    TooLong { name: String },
    #[error("{name:?} must start with an ASCII letter or digit")]
    BadStart { name: String },
    #[error("{name:?} contains {bad:?}; allowed are ASCII letters, digits, '_', '-' and '.'")]
    BadCharacter { name: String, bad: char },
    #[error("{relative:?} would leave {} (only plain names are allowed below it)", root.display())]
    LeavesRoot { root: PathBuf, relative: String },
}

/// `Ok` for a safe name; otherwise why not, quoting the name.
pub fn check_name(name: &str) -> Result<(), NameError> {
    if name.is_empty() {
        return Err(NameError::Empty);
    }
    if name.len() > MAX_NAME_BYTES {
        return Err(NameError::TooLong { name: name.to_string() });
    }
    if !name.starts_with(|c: char| c.is_ascii_alphanumeric()) {
        return Err(NameError::BadStart { name: name.to_string() });
    }
    if let Some(bad) = name.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))) {
        return Err(NameError::BadCharacter { name: name.to_string(), bad });
    }
    Ok(())
}

/// `root/relative`, refused unless `relative` is made only of plain names (no `..`, no
/// absolute part, no prefix), so the result stays under `root` lexically.
pub fn join_under(root: &Path, relative: &str) -> Result<PathBuf, NameError> {
    let path = Path::new(relative);
    if relative.is_empty() || !path.components().all(|c| matches!(c, Component::Normal(_))) {
        return Err(NameError::LeavesRoot { root: root.to_path_buf(), relative: relative.to_string() });
    }
    Ok(root.join(path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn safe_and_unsafe_names() {
        for ok in ["id000", "fox_03", "A-1.b", "0"] {
            assert!(check_name(ok).is_ok(), "{ok}");
        }
        for bad in
            ["", "../../../evil003", "..", ".hidden", "-rf", "a/b", "a\\b", "id 1", "ïd", "a\0b", &"x".repeat(129)]
        {
            assert!(check_name(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn join_under_keeps_paths_below_the_root() {
        let root = Path::new("/data/meshes");
        assert_eq!(join_under(root, "id1/frown.glb").unwrap(), root.join("id1/frown.glb"));
        for bad in ["../x.glb", "id1/../../x", "/etc/passwd", "", "./x"] {
            assert!(join_under(root, bad).is_err(), "{bad}");
        }
    }
}
