//! Feather (Arrow IPC file) tables, read with arrow-rs's `arrow-ipc`, and typed column
//! access that names the file and column in every error.
//!
//! A file is read into memory once and its record batches decoded from that buffer
//! (`FileDecoder`, zero-copy where the file is uncompressed): every block the footer
//! declares is checked against the file's length before it is sliced, so a truncated or
//! damaged file is an error, never a panic or an allocation of what it declares.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::*;
use arrow_array::{Array, RecordBatch};
use arrow_buffer::Buffer;
use arrow_ipc::convert::try_fb_to_schema;
use arrow_ipc::reader::{read_footer_length, FileDecoder};
use arrow_schema::{DataType, SchemaRef};

use super::ImportError;
use crate::log::read::{ExpansionLimits, EXPANSION_ENV};

const ARROW_MAGIC: &[u8] = b"ARROW1";

/// One feather file's columns, all record batches kept.
pub struct Table {
    path: PathBuf,
    schema: SchemaRef,
    batches: Vec<RecordBatch>,
    /// Size of the file in bytes.
    pub file_bytes: u64,
}

fn err(path: &Path, what: impl Into<String>) -> ImportError {
    ImportError { path: path.to_path_buf(), what: what.into() }
}

impl Table {
    /// Reads and decodes a whole feather (version 2, i.e. Arrow IPC file) file.
    pub fn read(path: &Path) -> Result<Table, ImportError> {
        let bytes = std::fs::read(path).map_err(|e| err(path, format!("cannot read: {e}")))?;
        Table::from_bytes(path, bytes)
    }

    /// Decodes the bytes of a feather file; `path` is only for messages.
    pub fn from_bytes(path: &Path, bytes: Vec<u8>) -> Result<Table, ImportError> {
        let len = bytes.len();
        if bytes.starts_with(b"FEA1") {
            return Err(err(path, "feather version 1 is not supported (write it as feather version 2)"));
        }
        if !bytes.starts_with(ARROW_MAGIC) {
            return Err(err(path, "not a feather file: it does not start with the Arrow IPC magic ARROW1"));
        }
        // ARROW1, 2 bytes padding, ..., footer, footer length (4 bytes), ARROW1.
        if len < 8 + 10 || !bytes.ends_with(ARROW_MAGIC) {
            return Err(err(
                path,
                format!("file is truncated: no Arrow IPC footer at its end ({len} bytes)"),
            ));
        }
        let trailer_start = len - 10;
        let mut trailer = [0u8; 10];
        trailer.copy_from_slice(&bytes[trailer_start..]);
        let footer_len = read_footer_length(trailer)
            .map_err(|e| err(path, format!("damaged footer: {}", one_line(&e))))?;
        if footer_len > trailer_start - 8 {
            return Err(err(
                path,
                format!("damaged footer: it declares {footer_len} bytes in a {len}-byte file"),
            ));
        }
        let footer_bytes = &bytes[trailer_start - footer_len..trailer_start];
        let footer = arrow_ipc::root_as_footer(footer_bytes)
            .map_err(|e| err(path, format!("damaged footer: {}", one_line(&e))))?;
        let schema = footer.schema().ok_or_else(|| err(path, "damaged footer: it has no schema"))?;
        let schema = Arc::new(
            try_fb_to_schema(schema).map_err(|e| err(path, format!("damaged schema: {}", one_line(&e))))?,
        );
        let mut decoder = FileDecoder::new(schema.clone(), footer.version());
        // Blocks must lie in the data between the leading magic and the footer.
        let data_end = trailer_start - footer_len;
        let block_range = |b: &arrow_ipc::Block, what: &str| -> Result<(usize, usize), ImportError> {
            let (off, meta, body) = (b.offset(), b.metaDataLength(), b.bodyLength());
            let bad = || err(path, format!("damaged file: a {what} block lies outside the file"));
            let off = usize::try_from(off).map_err(|_| bad())?;
            let meta_len = usize::try_from(meta).map_err(|_| bad())?;
            let body_len = usize::try_from(body).map_err(|_| bad())?;
            let total = meta_len.checked_add(body_len).ok_or_else(bad)?;
            let end = off.checked_add(total).ok_or_else(bad)?;
            if off < 8 || end > data_end || meta_len < 8 {
                return Err(bad());
            }
            Ok((off, total))
        };
        let dictionaries: Vec<(usize, usize, arrow_ipc::Block)> = footer
            .dictionaries()
            .iter()
            .flatten()
            .map(|b| block_range(b, "dictionary").map(|(o, l)| (o, l, *b)))
            .collect::<Result<_, _>>()?;
        let records: Vec<(usize, usize, arrow_ipc::Block)> = footer
            .recordBatches()
            .iter()
            .flatten()
            .map(|b| block_range(b, "record batch").map(|(o, l)| (o, l, *b)))
            .collect::<Result<_, _>>()?;
        let mut declared = 0u64;
        for &(off, total, block) in dictionaries.iter().chain(&records) {
            declared = declared.saturating_add(declared_bytes(path, &bytes[off..off + total], &block)?);
        }
        let limits = ExpansionLimits::default();
        if declared > limits.chunk_budget(len as u64) {
            return Err(err(
                path,
                format!(
                    "damaged file: its batches declare {declared} bytes uncompressed from a {len}-byte file, \
                     over {}:1 (set {EXPANSION_ENV} to allow more)",
                    limits.chunk_ratio
                ),
            ));
        }
        let buffer = Buffer::from_vec(bytes);
        for (off, total, block) in &dictionaries {
            decoder
                .read_dictionary(block, &buffer.slice_with_length(*off, *total))
                .map_err(|e| err(path, format!("damaged dictionary: {}", one_line(&e))))?;
        }
        let mut batches = Vec::with_capacity(records.len());
        for (off, total, block) in &records {
            let batch = decoder
                .read_record_batch(block, &buffer.slice_with_length(*off, *total))
                .map_err(|e| err(path, format!("damaged record batch: {}", one_line(&e))))?;
            batches.extend(batch);
        }
        Ok(Table { path: path.to_path_buf(), schema, batches, file_bytes: len as u64 })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn rows(&self) -> usize {
        self.batches.iter().map(|b| b.num_rows()).sum()
    }

    fn err(&self, what: impl Into<String>) -> ImportError {
        err(&self.path, what)
    }

    /// The column's array in each batch, or an error listing the columns there are.
    fn column(&self, name: &str) -> Result<(DataType, Vec<&dyn Array>), ImportError> {
        let Ok(index) = self.schema.index_of(name) else {
            let have: Vec<&str> = self.schema.fields().iter().map(|f| f.name().as_str()).collect();
            return Err(self.err(format!("missing column `{name}` (it has {})", have.join(", "))));
        };
        let arrays: Vec<&dyn Array> = self.batches.iter().map(|b| b.column(index).as_ref()).collect();
        if let Some(nulls) = arrays.iter().map(|a| a.null_count()).find(|&n| n > 0) {
            return Err(self.err(format!("column `{name}` has {nulls} null values")));
        }
        Ok((self.schema.field(index).data_type().clone(), arrays))
    }

    /// Whether the table has a column `name`.
    pub fn has_column(&self, name: &str) -> bool {
        self.schema.index_of(name).is_ok()
    }

    /// A numeric column (any integer or floating-point type) as `f64`.
    pub fn f64s(&self, name: &str) -> Result<Vec<f64>, ImportError> {
        self.numeric(name)
    }

    /// A numeric column as `f32` (the points of a sweep: no detour through `f64`).
    pub fn f32s(&self, name: &str) -> Result<Vec<f32>, ImportError> {
        self.numeric(name)
    }

    /// An integer column (nanosecond timestamps) as `u64`; negative values are errors.
    pub fn u64s(&self, name: &str) -> Result<Vec<u64>, ImportError> {
        self.numeric(name)
    }

    /// A numeric column converted to `T`, whatever primitive type it is stored as.
    fn numeric<T: Element>(&self, name: &str) -> Result<Vec<T>, ImportError> {
        let (dt, arrays) = self.column(name)?;
        let wrong = || self.err(format!("column `{name}` is {dt}, expected {}", T::WHAT));
        if dt.is_floating() && T::float(0.0).is_none() {
            return Err(wrong());
        }
        let negative = || self.err(format!("column `{name}` has a negative value"));
        let mut out = Vec::with_capacity(self.rows());
        for a in arrays {
            macro_rules! take {
                ($t:ty, $conv:ident, $as:ty) => {
                    for &v in a.as_primitive::<$t>().values().iter() {
                        out.push(T::$conv(v as $as).ok_or_else(negative)?);
                    }
                };
            }
            match dt {
                DataType::Float16 => {
                    for v in a.as_primitive::<Float16Type>().values().iter() {
                        out.push(T::single(v.to_f32()).ok_or_else(wrong)?);
                    }
                }
                DataType::Float32 => take!(Float32Type, single, f32),
                DataType::Float64 => take!(Float64Type, float, f64),
                DataType::Int8 => take!(Int8Type, int, i64),
                DataType::Int16 => take!(Int16Type, int, i64),
                DataType::Int32 => take!(Int32Type, int, i64),
                DataType::Int64 => take!(Int64Type, int, i64),
                DataType::UInt8 => take!(UInt8Type, uint, u64),
                DataType::UInt16 => take!(UInt16Type, uint, u64),
                DataType::UInt32 => take!(UInt32Type, uint, u64),
                DataType::UInt64 => take!(UInt64Type, uint, u64),
                _ => return Err(wrong()),
            }
        }
        Ok(out)
    }

    /// A string column (plain, large, view or dictionary-encoded).
    pub fn strings(&self, name: &str) -> Result<Vec<String>, ImportError> {
        let (dt, arrays) = self.column(name)?;
        let mut out = Vec::with_capacity(self.rows());
        for a in arrays {
            strings_of(a, &mut out)
                .map_err(|()| self.err(format!("column `{name}` is {dt}, expected strings")))?;
        }
        Ok(out)
    }
}

/// What a numeric column can be read as: `None` for a value that does not fit (a float
/// as an integer, a negative integer as `u64`).
trait Element: Sized {
    /// What the column was expected to hold, for messages.
    const WHAT: &'static str;
    fn float(v: f64) -> Option<Self>;
    fn single(v: f32) -> Option<Self>;
    fn int(v: i64) -> Option<Self>;
    fn uint(v: u64) -> Option<Self>;
}

impl Element for f64 {
    const WHAT: &'static str = "a number";
    fn float(v: f64) -> Option<f64> {
        Some(v)
    }
    fn single(v: f32) -> Option<f64> {
        Some(v as f64)
    }
    fn int(v: i64) -> Option<f64> {
        Some(v as f64)
    }
    fn uint(v: u64) -> Option<f64> {
        Some(v as f64)
    }
}

impl Element for f32 {
    const WHAT: &'static str = "a number";
    fn float(v: f64) -> Option<f32> {
        Some(v as f32)
    }
    fn single(v: f32) -> Option<f32> {
        Some(v)
    }
    fn int(v: i64) -> Option<f32> {
        Some(v as f32)
    }
    fn uint(v: u64) -> Option<f32> {
        Some(v as f32)
    }
}

impl Element for u64 {
    const WHAT: &'static str = "an integer";
    fn float(_: f64) -> Option<u64> {
        None
    }
    fn single(_: f32) -> Option<u64> {
        None
    }
    fn int(v: i64) -> Option<u64> {
        u64::try_from(v).ok()
    }
    fn uint(v: u64) -> Option<u64> {
        Some(v)
    }
}

/// Appends the strings of `a` to `out`; `Err` when it is not a string array.
fn strings_of(a: &dyn Array, out: &mut Vec<String>) -> Result<(), ()> {
    match a.data_type() {
        DataType::Utf8 => out.extend(a.as_string::<i32>().iter().map(|s| s.unwrap_or_default().to_string())),
        DataType::LargeUtf8 => {
            out.extend(a.as_string::<i64>().iter().map(|s| s.unwrap_or_default().to_string()))
        }
        DataType::Utf8View => {
            out.extend(a.as_string_view().iter().map(|s| s.unwrap_or_default().to_string()))
        }
        DataType::Dictionary(_, _) => {
            let dict = a.as_any_dictionary_opt().ok_or(())?;
            let mut values = Vec::with_capacity(dict.values().len());
            strings_of(dict.values().as_ref(), &mut values)?;
            for k in dict.normalized_keys() {
                out.push(values.get(k).cloned().ok_or(())?);
            }
        }
        _ => return Err(()),
    }
    Ok(())
}

/// An outside error's message on one line: flatbuffers' verifier, for one, appends the
/// path to the bad field on lines of their own.
fn one_line(e: &dyn std::fmt::Display) -> String {
    e.to_string().split_whitespace().collect::<Vec<_>>().join(" ")
}

/// The bytes a record or dictionary batch's buffers decode to, as its message declares
/// them: a compressed buffer's first 8 bytes are its uncompressed length (-1: stored as
/// is), which the codec would allocate before decompressing. `block` is the batch's
/// metadata and body.
fn declared_bytes(path: &Path, block: &[u8], meta: &arrow_ipc::Block) -> Result<u64, ImportError> {
    let bad = |what: &str| err(path, format!("damaged record batch: {what}"));
    let meta_len = meta.metaDataLength() as usize;
    // Encapsulated message: an optional continuation marker, the flatbuffer's length, it.
    let start = if block[..4] == [0xff; 4] { 8 } else { 4 };
    let message =
        arrow_ipc::root_as_message(block.get(start..meta_len).ok_or_else(|| bad("short metadata"))?)
            .map_err(|e| bad(&one_line(&e)))?;
    let batch = message
        .header_as_record_batch()
        .or_else(|| message.header_as_dictionary_batch().and_then(|d| d.data()));
    let Some(batch) = batch else {
        return Ok(0);
    };
    let compressed = batch.compression().is_some();
    let body = &block[meta_len..];
    let mut total = 0u64;
    for b in batch.buffers().iter().flatten() {
        let (off, n) = (b.offset(), b.length());
        let range = usize::try_from(off)
            .ok()
            .zip(usize::try_from(n).ok())
            .and_then(|(o, n)| Some(o..o.checked_add(n)?))
            .filter(|r| r.end <= body.len())
            .ok_or_else(|| {
                bad(&format!("a buffer at {off} of {n} bytes lies outside its {}-byte body", body.len()))
            })?;
        let data = &body[range];
        total = total.saturating_add(match data.get(..8).filter(|_| compressed) {
            Some(prefix) => {
                let declared = i64::from_le_bytes(prefix.try_into().expect("8 bytes"));
                if declared < 0 {
                    data.len() as u64 - 8
                } else {
                    declared as u64
                }
            }
            None => data.len() as u64,
        });
    }
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn error(bytes: &[u8]) -> String {
        match Table::from_bytes(Path::new("t.feather"), bytes.to_vec()) {
            Ok(_) => panic!("{bytes:?} decoded"),
            Err(e) => e.to_string(),
        }
    }

    /// A feather file of one LZ4-compressed `u16` column of `rows` values.
    fn compressed(rows: usize) -> Vec<u8> {
        use arrow_array::UInt16Array;
        use arrow_ipc::writer::{FileWriter, IpcWriteOptions};
        use arrow_schema::{Field, Schema};
        let schema = Arc::new(Schema::new(vec![Field::new("v", DataType::UInt16, false)]));
        let column = UInt16Array::from_iter_values((0..rows).map(|i| (i % 7) as u16));
        let batch = RecordBatch::try_new(schema.clone(), vec![Arc::new(column)]).unwrap();
        let options = IpcWriteOptions::default()
            .try_with_compression(Some(arrow_ipc::CompressionType::LZ4_FRAME))
            .unwrap();
        let mut out = Vec::new();
        let mut w = FileWriter::try_new_with_options(&mut out, &schema, options).unwrap();
        w.write(&batch).unwrap();
        w.finish().unwrap();
        drop(w);
        out
    }

    #[test]
    fn a_buffer_declaring_more_than_its_file_can_hold_is_refused_before_decompressing() {
        let bytes = compressed(1000);
        let table = Table::from_bytes(Path::new("t.feather"), bytes.clone()).unwrap();
        assert_eq!(table.u64s("v").unwrap()[..8], [0, 1, 2, 3, 4, 5, 6, 0]);
        // The column's buffer is prefixed by its uncompressed length, 2,000 bytes: claim 1 TiB.
        let prefix = 2000i64.to_le_bytes();
        let at: Vec<usize> = (0..bytes.len() - 8).filter(|&i| bytes[i..i + 8] == prefix).collect();
        assert_eq!(at.len(), 1, "one buffer declares 2,000 bytes");
        let mut hostile = bytes;
        hostile[at[0]..at[0] + 8].copy_from_slice(&(1i64 << 40).to_le_bytes());
        let e = error(&hostile);
        assert!(e.starts_with("t.feather: damaged file: its batches declare 1099511627776 bytes"), "{e}");
    }

    #[test]
    fn damaged_files_are_errors_naming_the_file() {
        let mut huge_footer = b"ARROW1\0\0".to_vec();
        huge_footer.extend([0u8; 16]);
        huge_footer.extend(1000i32.to_le_bytes());
        huge_footer.extend(b"ARROW1");
        let mut garbage_footer = b"ARROW1\0\0".to_vec();
        garbage_footer.extend([0xAB; 32]);
        garbage_footer.extend(16i32.to_le_bytes());
        garbage_footer.extend(b"ARROW1");
        let cases: [(&[u8], &str); 6] = [
            (b"", "does not start with the Arrow IPC magic"),
            (b"FEA1 an old feather file", "feather version 1 is not supported"),
            (b"PAR1 a parquet file", "not a feather file"),
            (b"ARROW1\0\0some record batches, then the file ends", "file is truncated"),
            (&huge_footer, "damaged footer: it declares 1000 bytes"),
            (&garbage_footer, "damaged footer"),
        ];
        for (bytes, want) in cases {
            let e = error(bytes);
            assert!(e.starts_with("t.feather: ") && e.contains(want), "{e}");
        }
    }
}
