//! Every stage's Parquet schema is documented: the tables of docs/schemas.md and
//! docs/stages.md list each stage's columns, in order, with their types and nullability,
//! exactly as the stage's row type (`table_row!`) writes them.

use rhpipe_engine::arrow::datatypes::{DataType, SchemaRef};
use std::collections::BTreeMap;
use std::path::Path;

/// The documented type of a column: `utf8`, `list<float32>`, ... and `, null` when nullable.
fn documented_type(data_type: &DataType, nullable: bool) -> String {
    let name = match data_type {
        DataType::Utf8 => "utf8".to_string(),
        DataType::Boolean => "bool".to_string(),
        DataType::Binary => "binary".to_string(),
        DataType::UInt8 => "uint8".to_string(),
        DataType::UInt32 => "uint32".to_string(),
        DataType::UInt64 => "uint64".to_string(),
        DataType::Float32 => "float32".to_string(),
        DataType::Float64 => "float64".to_string(),
        DataType::List(item) => format!("list<{}>", documented_type(item.data_type(), false)),
        other => panic!("no documented name for {other:?}"),
    };
    if nullable {
        format!("{name}, null")
    } else {
        name
    }
}

/// Per stage, its documented (column, type) rows: the table after a line that starts with
/// "`<stage>` —".
fn documented(text: &str) -> BTreeMap<String, Vec<(String, String)>> {
    let mut out: BTreeMap<String, Vec<(String, String)>> = BTreeMap::new();
    let mut stage: Option<String> = None;
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix('`').filter(|r| r.contains("` —")) {
            stage = rest.split('`').next().map(str::to_string);
            continue;
        }
        let Some(current) = &stage else { continue };
        if !line.starts_with('|') {
            if !line.trim().is_empty() && out.contains_key(current) {
                stage = None;
            }
            continue;
        }
        let cells: Vec<&str> = line.trim_matches('|').split('|').map(str::trim).collect();
        if cells.len() < 2 || cells[0] == "column" || cells[0].starts_with("---") {
            out.entry(current.clone()).or_default();
            continue;
        }
        for name in cells[0].split(", ") {
            out.entry(current.clone()).or_default().push((name.trim_matches('`').to_string(), cells[1].to_string()));
        }
    }
    out
}

#[test]
fn every_stage_table_is_documented_as_written() {
    use rhpipe_stages::*;
    let schemas: [(&str, SchemaRef); 11] = [
        ("ingest", ingest::IngestedImage::schema()),
        ("catalog", catalog::CatalogRow::schema()),
        ("import", import::ImportedMesh::schema()),
        ("filter", filter::Accepted::schema()),
        ("align", align::AlignedMesh::schema()),
        ("segment", segment::RegionMask::schema()),
        ("voxelize", voxelize::VoxelRow::schema()),
        ("register", register::Registered::schema()),
        ("train", train::TrainStep::schema()),
        ("evaluate", evaluate::Evaluated::schema()),
        ("report", report::ReportFile::schema()),
    ];
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut docs = BTreeMap::new();
    for file in ["docs/schemas.md", "docs/stages.md"] {
        docs.extend(documented(&std::fs::read_to_string(root.join(file)).unwrap()));
    }
    for (stage, schema) in schemas {
        let written: Vec<(String, String)> = schema
            .fields()
            .iter()
            .map(|f| (f.name().to_string(), documented_type(f.data_type(), f.is_nullable())))
            .collect();
        let Some(documented) = docs.get(stage) else { panic!("`{stage}`'s table is not documented") };
        assert_eq!(documented, &written, "`{stage}`: the documented columns (left) are not the written ones (right)");
    }
}
