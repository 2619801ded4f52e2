//! Upstream columns a stage reads one value at a time ([`crate::Stage::UPSTREAM_STREAMED`]).
//!
//! Why: a shard's upstream rows are decoded whole before the stage runs, so a stage that
//! renders one mesh at a time still held every mesh of its shard — `evaluate` with six
//! methods held three times the meshes of two. A streamed column is left out of that read;
//! the stage asks for one value ([`StreamedColumn::value`]) when it needs it, and the engine
//! reads just that value's pages from the shard's Parquet file (its offset index, written by
//! default, locates them). The files are opened before the stage runs and kept open, so a
//! value is read from the very table the engine verified, even if another process
//! republishes the shard meanwhile (a rename gives the path a new file).

use crate::error::EngineError;
use arrow::array::{Array, BinaryArray, BooleanArray};
use arrow::record_batch::RecordBatch;
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder, RowSelection, RowSelector,
};
use parquet::arrow::ProjectionMask;
use parquet::file::metadata::PageIndexPolicy;
use std::fs::File;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

/// A binary column of an upstream's shard files, read value by value. Row `row` of the
/// `batch`-th upstream batch the stage was handed is the value's address.
pub struct StreamedColumn {
    name: String,
    /// Per shard file: the file, and the column's index among its root columns.
    sources: Vec<(Arc<ShardFile>, usize)>,
    /// Per batch handed to the stage: its file (in `sources`) and each row's row in that file.
    batches: Vec<(usize, Vec<u64>)>,
}

/// One shard file, opened once for every streamed column of it.
struct ShardFile {
    path: PathBuf,
    /// Reads take turns: clones of a `File` share its offset.
    file: Mutex<File>,
    metadata: ArrowReaderMetadata,
}

impl StreamedColumn {
    /// The value at `row` of the `batch`-th upstream batch (`None`: null).
    pub fn value(&self, batch: usize, row: usize) -> Result<Option<Vec<u8>>, EngineError> {
        let missing = || EngineError::NoStreamedRow { column: self.name.clone(), batch, row };
        let (source, rows) = self.batches.get(batch).ok_or_else(missing)?;
        let at = *rows.get(row).ok_or_else(missing)?;
        let (file, column) = &self.sources[*source];
        file.value(*column, at)
    }

    /// The column's name.
    pub fn name(&self) -> &str {
        &self.name
    }
}

impl ShardFile {
    /// The value of root column `column` at row `at` of the file.
    fn value(&self, column: usize, at: u64) -> Result<Option<Vec<u8>>, EngineError> {
        let error = |message: String| EngineError::Parquet { path: self.path.clone(), message };
        // The row group holding the row, and the row's place in it.
        let (mut group, mut first) = (0usize, 0u64);
        let groups = self.metadata.metadata().row_groups();
        while group < groups.len() && first + groups[group].num_rows() as u64 <= at {
            first += groups[group].num_rows() as u64;
            group += 1;
        }
        let Some(rows) = groups.get(group).map(|g| g.num_rows() as usize) else {
            return Err(error(format!("no row {at} in this file")));
        };
        let skip = (at - first) as usize;
        let selection = RowSelection::from(vec![
            RowSelector::skip(skip),
            RowSelector::select(1),
            RowSelector::skip(rows - skip - 1),
        ]);
        let file = self.file.lock().map_err(|_| error("a reader of this file panicked".into()))?;
        let input = file.try_clone().map_err(|e| error(e.to_string()))?;
        let mask = ProjectionMask::roots(self.metadata.metadata().file_metadata().schema_descr(), [column]);
        let reader = ParquetRecordBatchReaderBuilder::new_with_metadata(input, self.metadata.clone())
            .with_row_groups(vec![group])
            .with_projection(mask)
            .with_row_selection(selection)
            .build()
            .map_err(|e| error(e.to_string()))?;
        for batch in reader {
            let batch = batch.map_err(|e| error(e.to_string()))?;
            if batch.num_rows() == 0 {
                continue;
            }
            let values = batch
                .column(0)
                .as_any()
                .downcast_ref::<BinaryArray>()
                .ok_or_else(|| error(format!("column `{}` is not binary", batch.schema().field(0).name())))?;
            return Ok(values.is_valid(0).then(|| values.value(0).to_vec()));
        }
        Err(error(format!("row {at} was not read")))
    }
}

/// An upstream as a stage is handed it: its decoded batches and its streamed columns.
pub(crate) struct UpstreamRead {
    pub batches: Vec<RecordBatch>,
    pub streamed: Vec<StreamedColumn>,
}

impl UpstreamRead {
    /// Keeps the rows `keep` selects of each batch (the streamed columns follow).
    pub fn filter(
        self,
        keep: impl Fn(&RecordBatch) -> Option<BooleanArray>,
    ) -> Result<UpstreamRead, arrow::error::ArrowError> {
        let masks: Vec<Option<BooleanArray>> = self.batches.iter().map(&keep).collect();
        let batches = self
            .batches
            .iter()
            .zip(&masks)
            .map(|(b, m)| m.as_ref().map_or(Ok(b.clone()), |m| arrow::compute::filter_record_batch(b, m)))
            .collect::<Result<_, _>>()?;
        let streamed = self
            .streamed
            .into_iter()
            .map(|column| {
                let kept = column
                    .batches
                    .into_iter()
                    .zip(&masks)
                    .map(|((source, rows), mask)| {
                        (
                            source,
                            rows.into_iter()
                                .enumerate()
                                .filter(|(i, _)| mask.as_ref().is_none_or(|m| m.value(*i)))
                                .map(|(_, r)| r)
                                .collect(),
                        )
                    })
                    .collect();
                StreamedColumn { batches: kept, ..column }
            })
            .collect();
        Ok(UpstreamRead { batches, streamed })
    }
}

/// Reads the shard files `paths` in order: `columns` (empty: all) but `streamed` decoded,
/// the `streamed` ones left to [`StreamedColumn::value`].
pub(crate) fn read(paths: &[PathBuf], columns: &[&str], streamed: &[&str]) -> Result<UpstreamRead, EngineError> {
    let mut read = UpstreamRead {
        batches: Vec::new(),
        streamed: streamed
            .iter()
            .map(|name| StreamedColumn { name: name.to_string(), sources: Vec::new(), batches: Vec::new() })
            .collect(),
    };
    for path in paths {
        let parquet_error = |message: String| EngineError::Parquet { path: path.to_path_buf(), message };
        let file = File::open(path).map_err(|e| EngineError::io(path, e))?;
        let metadata = ArrowReaderMetadata::load(
            &file,
            ArrowReaderOptions::new().with_page_index_policy(PageIndexPolicy::Optional),
        )
        .map_err(|e| parquet_error(e.to_string()))?;
        let schema = metadata.schema().clone();
        let index = |c: &str| schema.index_of(c).map_err(|_| parquet_error(format!("no column `{c}`")));
        let decoded: Vec<usize> = if columns.is_empty() {
            (0..schema.fields().len()).filter(|i| !streamed.contains(&schema.field(*i).name().as_str())).collect()
        } else {
            columns.iter().filter(|c| !streamed.contains(c)).map(|c| index(c)).collect::<Result<_, _>>()?
        };
        let mask = ProjectionMask::roots(metadata.metadata().file_metadata().schema_descr(), decoded);
        let input = file.try_clone().map_err(|e| EngineError::io(path, e))?;
        let reader = ParquetRecordBatchReaderBuilder::new_with_metadata(input, metadata.clone())
            .with_projection(mask)
            .build()
            .map_err(|e| parquet_error(e.to_string()))?;
        let mut first = 0u64;
        for batch in reader {
            let batch = batch.map_err(|e| parquet_error(e.to_string()))?;
            let rows: Vec<u64> = (first..first + batch.num_rows() as u64).collect();
            first += batch.num_rows() as u64;
            for column in &mut read.streamed {
                column.batches.push((column.sources.len(), rows.clone()));
            }
            read.batches.push(batch);
        }
        let shared = Arc::new(ShardFile { path: path.clone(), file: Mutex::new(file), metadata });
        for column in &mut read.streamed {
            column.sources.push((shared.clone(), index(&column.name)?));
        }
    }
    Ok(read)
}
