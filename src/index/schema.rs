//! The index schema, in one place and versioned: field names, how each per-timestep
//! column is quantized, and the Quickwit doc mapping of the same documents
//! (`src/index/quickwit-index-config.json`, checked by a test).
//!
//! Two kinds of documents share one tantivy index:
//!
//! - one **log document** per log (`kind` = `log`, `row` = 0): what a log-level listing
//!   needs, as stored JSON (`meta`), and `n_steps`;
//! - one **step document** per (log, timestep) (`row` = 1 + timestep): `t_ms` and every
//!   column of [`crate::pool::Column`], quantized, as fast fields, plus a `present` term
//!   per column that is above 0 (the candidate filter of a query).
//!
//! A log's documents are added in one batch, log document first, so they are contiguous in
//! one segment: the log document of step document `d` is `d - row(d)`.

use serde_json::json;
use tantivy::schema::{
    Field, IndexRecordOption, NumericOptions, Schema, TextFieldIndexing, TextOptions, STORED,
};

use crate::labels::AttributeKind;
use crate::pool::Column;

/// Bump on any change to fields, quantization or document layout; an index built with
/// another version is refused with a hint to rebuild.
pub const SCHEMA_VERSION: u32 = 1;

/// Field names.
pub const LOG_KEY: &str = "log_key";
pub const KIND: &str = "kind";
pub const ROW: &str = "row";
pub const T_MS: &str = "t_ms";
pub const N_STEPS: &str = "n_steps";
pub const META: &str = "meta";
pub const PRESENT: &str = "present";
/// The `kind` of log documents.
pub const KIND_LOG: &str = "log";

/// The fields of the schema, resolved.
#[derive(Clone, Debug)]
pub struct Fields {
    pub log_key: Field,
    pub kind: Field,
    pub row: Field,
    pub t_ms: Field,
    pub n_steps: Field,
    pub meta: Field,
    pub present: Field,
    /// By [`Column::slot`].
    pub columns: Vec<Field>,
}

/// The fast-field name of a column: `s_braking_front`, `p_intersection_front`.
pub fn field_name(c: Column) -> String {
    match c {
        Column::Score(a, r) => format!("s_{}_{}", a.name(), r.name()),
        Column::Presence(m, r) => format!("p_{}_{}", m.name(), r.name()),
    }
}

/// The `present` term of a column: `braking@front`, `intersection@front?`.
pub fn present_term(c: Column) -> String {
    crate::query::plan::column_name(c)
}

/// Quantization step of a column: probabilities 1/100, densities 1/4 of an actor, speed
/// 1/4 m/s, presence 1.
///
/// A value is stored as `2k` when it is (within 1e-4 of a step) the multiple `k * step`,
/// and as `2k + 1` when it lies strictly between `k * step` and `(k + 1) * step`; it reads
/// back as `q * step / 2`. So every comparison with a threshold that is a multiple of the
/// step (`braking > 0.5`, `pedestrian_density >= 1`, `speed > 10`) gives the same answer on
/// stored values as on exact ones, at the cost of one bit.
pub fn step(c: Column) -> f32 {
    match c {
        Column::Presence(..) => 1.0,
        Column::Score(a, _) => match a.kind() {
            AttributeKind::Discrete => 0.01,
            AttributeKind::Density | AttributeKind::Continuous => 0.25,
        },
    }
}

/// The largest value a column can hold (larger values are clamped).
pub fn max_value(c: Column) -> f32 {
    match c {
        Column::Presence(..) => 1.0,
        Column::Score(a, _) => match a.kind() {
            AttributeKind::Discrete => 1.0,
            // 1e5 actors or m/s: far beyond anything real, still small integers.
            AttributeKind::Density | AttributeKind::Continuous => 100_000.0,
        },
    }
}

/// How close to a multiple of the step a value counts as that multiple: the query
/// engine's comparison tolerance, so that both agree.
const SNAP: f64 = crate::query::plan::COMPARISON_TOLERANCE;

pub fn quantize(c: Column, v: f32) -> u64 {
    let v = if v.is_finite() { f64::from(v.clamp(0.0, max_value(c))) } else { 0.0 };
    let s = f64::from(step(c));
    let k = ((v + SNAP) / s).floor();
    2 * k as u64 + u64::from(v - k * s > SNAP)
}

pub fn dequantize(c: Column, q: u64) -> f32 {
    (q as f64 * f64::from(step(c)) / 2.0) as f32
}

fn fast_u64() -> NumericOptions {
    NumericOptions::default().set_fast()
}

fn raw_indexed() -> TextOptions {
    TextOptions::default().set_indexing_options(
        TextFieldIndexing::default().set_tokenizer("raw").set_index_option(IndexRecordOption::Basic),
    )
}

/// The schema and its fields.
pub fn build() -> (Schema, Fields) {
    let mut b = Schema::builder();
    let log_key = b.add_text_field(LOG_KEY, raw_indexed());
    let kind = b.add_text_field(KIND, raw_indexed());
    let row = b.add_u64_field(ROW, fast_u64());
    let t_ms = b.add_u64_field(T_MS, fast_u64());
    let n_steps = b.add_u64_field(N_STEPS, fast_u64());
    let meta = b.add_text_field(META, STORED);
    let present = b.add_text_field(PRESENT, raw_indexed());
    let columns = Column::all().into_iter().map(|c| b.add_u64_field(&field_name(c), fast_u64())).collect();
    let schema = b.build();
    (schema, Fields { log_key, kind, row, t_ms, n_steps, meta, present, columns })
}

/// The fields of an opened index's schema, checked against [`build`].
pub fn fields(schema: &Schema) -> Result<Fields, String> {
    let get = |name: &str| schema.get_field(name).map_err(|_| format!("the index has no field `{name}`"));
    let columns = Column::all().into_iter().map(|c| get(&field_name(c))).collect::<Result<_, _>>()?;
    Ok(Fields {
        log_key: get(LOG_KEY)?,
        kind: get(KIND)?,
        row: get(ROW)?,
        t_ms: get(T_MS)?,
        n_steps: get(N_STEPS)?,
        meta: get(META)?,
        present: get(PRESENT)?,
        columns,
    })
}

/// The same documents as a Quickwit index config (doc mapping), for the scale-out path.
pub fn quickwit_index_config() -> serde_json::Value {
    let raw = |name: &str, description: &str| {
        json!({"name": name, "type": "text", "tokenizer": "raw", "record": "basic",
               "stored": false, "fast": false, "description": description})
    };
    let fast = |name: String, description: String| {
        json!({"name": name, "type": "u64", "stored": false, "indexed": false, "fast": true,
               "description": description})
    };
    let mut fields = vec![
        raw(LOG_KEY, "the log's key (its canonical path); on every document of the log"),
        raw(KIND, "`log` on the one log document of a log"),
        fast(ROW.into(), "0 on the log document, 1 + timestep on step documents".into()),
        fast(T_MS.into(), "milliseconds from the log's start; on the log document, the frame period".into()),
        fast(N_STEPS.into(), "number of timesteps, on the log document".into()),
        json!({"name": META, "type": "json", "stored": true, "indexed": false,
               "description": "the log document's metadata (path, log id, network, split, fingerprint)"}),
        json!({"name": PRESENT, "type": "array<text>", "tokenizer": "raw", "record": "basic",
               "stored": false, "fast": false,
               "description": "`attribute@region` for every column above 0 at this timestep"}),
    ];
    for c in Column::all() {
        fields.push(fast(field_name(c), format!("{} in steps of {}", present_term(c), step(c))));
    }
    json!({
        "version": "0.8",
        "index_id": format!("sdvsearch-v{SCHEMA_VERSION}"),
        "doc_mapping": {
            "mode": "strict",
            "field_mappings": fields,
        },
        "indexing_settings": {"commit_timeout_secs": 10},
        "search_settings": {"default_search_fields": [PRESENT]},
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::Attribute;
    use crate::query::plan::compare;
    use crate::query::{CmpOp, Region};

    #[test]
    fn quantization_round_trips_within_half_a_step() {
        for c in Column::all() {
            for v in [0.0f32, 0.004, 0.5, 0.77, 1.0, 3.3, 17.9, 0.999_999_9] {
                let v = v.min(max_value(c));
                let back = dequantize(c, quantize(c, v));
                assert!((back - v).abs() <= step(c) / 2.0 + 1e-6, "{c:?} {v} -> {back}");
                // Comparisons with thresholds on the step grid are preserved.
                for k in 0..8 {
                    let t = f64::from(k as f32 * step(c));
                    for op in [CmpOp::Gt, CmpOp::Ge, CmpOp::Lt, CmpOp::Le] {
                        assert_eq!(
                            compare(op, back.into(), t),
                            compare(op, v.into(), t),
                            "{c:?} {v} {op:?} {t}"
                        );
                    }
                }
            }
        }
        let speed = Column::Score(Attribute::Speed, Region::Front);
        assert_eq!(quantize(speed, f32::NAN), 0);
        assert_eq!(quantize(speed, -3.0), 0);
    }

    #[test]
    fn the_quickwit_config_matches_the_schema() {
        let checked_in: serde_json::Value =
            serde_json::from_str(include_str!("quickwit-index-config.json")).expect("valid JSON");
        assert!(
            checked_in == quickwit_index_config(),
            "src/index/quickwit-index-config.json is stale: regenerate it with \
             `sdvsearch index doc-mapping > src/index/quickwit-index-config.json`"
        );
        let (schema, _) = build();
        let names: Vec<&str> = checked_in["doc_mapping"]["field_mappings"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f["name"].as_str().unwrap())
            .collect();
        let ours: Vec<&str> = schema.fields().map(|(_, e)| e.name()).collect();
        assert_eq!(names, ours);
    }
}
