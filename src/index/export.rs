//! `index export --ndjson`: the index's documents as newline-delimited JSON, one document
//! per line, for Quickwit's ingest API with the doc mapping of `index doc-mapping`
//! ([`super::schema::quickwit_index_config`]).
//!
//! The documents are the very ones `index build` writes, rebuilt from the stored columns,
//! places and poses by the builder's own code ([`super::build::stored_log_operations`], which
//! also moves a moved log's documents), so the values are the stored ones. A field the mapping declares `array<...>` is written as a
//! JSON array, any other as its single value; `meta` as the JSON object it holds. Logs go in
//! the order of their keys, each as its log document then its step documents.

use std::collections::BTreeSet;
use std::io::Write;

use anyhow::{Context, Result};
use tantivy::indexer::UserOperation;
use tantivy::Document;

use super::build::stored_log_operations;
use super::schema;
use super::Searcher;

/// What an export wrote.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ExportReport {
    pub logs: u64,
    pub documents: u64,
    pub bytes: u64,
}

/// Writes every document of the index at its last commit to `out`, one JSON object per line.
pub fn export_ndjson(searcher: &Searcher, out: &mut dyn Write) -> Result<ExportReport> {
    let mapping = schema::quickwit_index_config();
    let arrays: BTreeSet<String> = mapping["doc_mapping"]["field_mappings"]
        .as_array()
        .context("the doc mapping lists its fields")?
        .iter()
        .filter(|f| f["type"].as_str().is_some_and(|t| t.starts_with("array<")))
        .filter_map(|f| f["name"].as_str().map(str::to_string))
        .collect();
    let tantivy_schema = searcher.parts()[0].tantivy().schema();
    let mut logs: Vec<(super::IndexedLog, super::search::LogRef)> =
        searcher.log_refs()?.into_iter().map(|r| Ok((searcher.log(r)?, r))).collect::<Result<_>>()?;
    logs.sort_by(|a, b| a.0.key.cmp(&b.0.key));
    let mut report = ExportReport::default();
    for (meta, r) in logs {
        let key = &meta.key;
        for op in stored_log_operations(searcher, r, &meta)?.0 {
            let UserOperation::Add(doc) = op else { continue };
            let named = doc.to_named_doc(tantivy_schema);
            let mut object = serde_json::Map::new();
            for (name, values) in named.0 {
                let mut values: Vec<serde_json::Value> =
                    values.iter().map(serde_json::to_value).collect::<Result<_, _>>()?;
                let value = if name == schema::META {
                    let text = values.pop().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default();
                    serde_json::from_str(&text)
                        .with_context(|| format!("{key}: its stored metadata is not JSON"))?
                } else if arrays.contains(&name) {
                    serde_json::Value::Array(values)
                } else {
                    values.pop().unwrap_or(serde_json::Value::Null)
                };
                object.insert(name, value);
            }
            let line = serde_json::to_string(&object)?;
            out.write_all(line.as_bytes())?;
            out.write_all(b"\n")?;
            report.documents += 1;
            report.bytes += line.len() as u64 + 1;
        }
        report.logs += 1;
    }
    out.flush()?;
    Ok(report)
}
