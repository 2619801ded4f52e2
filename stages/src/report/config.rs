//! `report:`'s config and errors.

use super::*;

/// `report:` config section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReportConfig {
    /// Where `rhpipe run` writes the report's files.
    pub out: PathBuf,
    /// Include the measured `Time` column.
    pub runtime: bool,
    /// Rows of the local-amplitude table: region -> expressions (those evaluated are shown).
    pub amplitude_rows: BTreeMap<String, Vec<String>>,
    /// Contact sheets for at most this many identities, the first in identity order (0: none).
    /// Each is a PNG of ~0.2 MB held in the report's table and one `<img>` in `index.html`:
    /// the release's 33,724 would make a 6 GB report (over the 2 GiB of one binary column)
    /// that no browser opens.
    pub sheets: usize,
}

impl Default for ReportConfig {
    fn default() -> Self {
        let rows = |v: &[&str]| v.iter().map(|s| s.to_string()).collect();
        ReportConfig {
            out: PathBuf::from(".rhpipe/report"),
            runtime: true,
            amplitude_rows: BTreeMap::from([
                (
                    "eye".to_string(),
                    rows(&["close_m_close_e", "close_m_0_25o_e", "close_m_halfo_e", "close_m_0_75o_e"]),
                ),
                ("mouth".to_string(), rows(&["frown", "close_m_smile", "halfo_m_o_e", "open_m_open_e"])),
            ]),
            sheets: 100,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("evaluate results were computed under different protocols: `{field}` is {a} in some rows and {b} in others; re-run evaluate with one protocol")]
    MixedProtocols { field: String, a: String, b: String },
    #[error("cannot draw a contact sheet: {0}")]
    Image(String),
}
