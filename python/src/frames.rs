//! Frames and data-file text. A frame handed to `Model.run` becomes the
//! text of the data file it stands for, read by the library's own reader
//! (`engine::datafile::parse_csv`): the same columns, units, defaults,
//! checks and diagnostics as `calc run --data`. Rust writes every number
//! with the shortest text that reads back to the same double, so nothing
//! is lost on the way. `calc simulate`'s text comes back the same way.

use crate::errors::Failure;
use numpy::ndarray::{Array2, ArrayView2};

/// The column of row labels (schedule stages); every other column is numeric.
pub const LABEL: &str = "label";

/// A frame as the Python side hands it over: the header in order, the
/// numeric columns (all but `label`) as one row-major array, the labels.
pub struct Columns<'a> {
    pub header: &'a [String],
    pub numeric: ArrayView2<'a, f64>,
    pub labels: Option<&'a [String]>,
}

/// The data file `cols` stands for.
pub fn to_csv(stage: &str, cols: &Columns) -> Result<String, Failure> {
    let has_label = cols.header.iter().any(|h| h == LABEL);
    let n_numeric = cols.header.len() - usize::from(has_label);
    let rows = cols.numeric.nrows();
    if cols.numeric.ncols() != n_numeric {
        return Err(Failure::data(format!(
            "the data for stage `{stage}`: {} numeric columns named, {} given",
            n_numeric,
            cols.numeric.ncols()
        )));
    }
    match (has_label, cols.labels) {
        (true, Some(l)) if l.len() == rows => {}
        (false, None) => {}
        _ => return Err(Failure::data(format!("the data for stage `{stage}`: the labels do not match the rows"))),
    }
    let mut w = csv::WriterBuilder::new().from_writer(Vec::new());
    let fail = |e: csv::Error| Failure::data(format!("the data for stage `{stage}`: {e}"));
    w.write_record(cols.header).map_err(fail)?;
    let mut record: Vec<String> = Vec::with_capacity(cols.header.len());
    for r in 0..rows {
        record.clear();
        let mut j = 0;
        for h in cols.header {
            if h == LABEL {
                record.push(cols.labels.map(|l| l[r].clone()).unwrap_or_default());
            } else {
                record.push(format!("{}", cols.numeric[(r, j)]));
                j += 1;
            }
        }
        w.write_record(&record).map_err(fail)?;
    }
    let bytes = w.into_inner().map_err(|e| Failure::data(format!("the data for stage `{stage}`: {e}")))?;
    String::from_utf8(bytes).map_err(|_| Failure::data(format!("the data for stage `{stage}` is not UTF-8")))
}

/// A data file's text as columns: the header, the numeric columns as one
/// array (rows by columns), their names, and the labels if any.
pub struct Table {
    pub header: Vec<String>,
    pub numeric: Array2<f64>,
    pub numeric_names: Vec<String>,
    pub labels: Option<Vec<String>>,
}

/// Reads back the text `calc simulate` writes.
pub fn from_csv(text: &str) -> Result<Table, Failure> {
    let mut r = csv::ReaderBuilder::new().comment(Some(b'#')).from_reader(text.as_bytes());
    let bug =
        |e: csv::Error| Failure::data(format!("calc wrote data it cannot read back ({e}); this is a bug in calc"));
    let header: Vec<String> = r.headers().map_err(bug)?.iter().map(str::to_string).collect();
    let label = header.iter().position(|h| h == LABEL);
    let numeric_names: Vec<String> = header.iter().filter(|h| *h != LABEL).cloned().collect();
    let mut values = Vec::new();
    let mut labels = label.map(|_| Vec::new());
    let mut rows = 0;
    for rec in r.records() {
        let rec = rec.map_err(bug)?;
        for (k, field) in rec.iter().enumerate() {
            if Some(k) == label {
                if let Some(l) = labels.as_mut() {
                    l.push(field.to_string());
                }
            } else {
                let v = field
                    .parse::<f64>()
                    .map_err(|_| Failure::data(format!("calc wrote `{field}` as a number; this is a bug in calc")))?;
                values.push(v);
            }
        }
        rows += 1;
    }
    let numeric = Array2::from_shape_vec((rows, numeric_names.len()), values)
        .map_err(|e| Failure::data(format!("calc wrote ragged data ({e}); this is a bug in calc")))?;
    Ok(Table { header, numeric, numeric_names, labels })
}
