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
//! - each step document also holds the timestep's **places** ([`crate::places`]) as
//!   multi-valued fast fields, one value per place in the same order in each: `pl_where`
//!   (its kind and the regions it touches, [`pack_where`]: what queries read), `pl_geom`
//!   (position and extent in the SDV frame, [`pack_geom`]),
//!   `pl_track` (1 + the track's position in the log document's track list, 0 for none)
//!   and `pl_<attribute>` for every per-place attribute, quantized as its columns are;
//!   and the SDV's pose (`sdv_x_cm`, `sdv_y_cm`, `sdv_yaw_mdeg`), which places a place in
//!   the map frame.
//!
//! A log's documents are added in one batch, log document first, so they are contiguous in
//! one segment: the log document of step document `d` is `d - row(d)`.

use serde_json::json;
use tantivy::schema::{
    Field, IndexRecordOption, NumericOptions, Schema, TextFieldIndexing, TextOptions, STORED,
};

use crate::labels::{Attribute, AttributeKind};
use crate::pool::Column;

/// Bump on any change to fields, quantization or document layout; an index built with
/// another version is refused with a hint to rebuild.
pub const SCHEMA_VERSION: u32 = 2;

/// Field names.
pub const LOG_KEY: &str = "log_key";
pub const KIND: &str = "kind";
pub const ROW: &str = "row";
pub const T_MS: &str = "t_ms";
pub const N_STEPS: &str = "n_steps";
pub const META: &str = "meta";
pub const PRESENT: &str = "present";
pub const SDV_X_CM: &str = "sdv_x_cm";
pub const SDV_Y_CM: &str = "sdv_y_cm";
pub const SDV_YAW_MDEG: &str = "sdv_yaw_mdeg";
pub const PLACE_GEOM: &str = "pl_geom";
pub const PLACE_WHERE: &str = "pl_where";
/// On log documents only: [`key_hash`] of the log's key, the tie-break of the ranking.
pub const KEY_HASH: &str = "key_hash";

/// A stable 64-bit hash of a log's key (FNV-1a): hits that tie on score and duration are
/// ranked by it, the same whatever the build's segments or jobs.
pub fn key_hash(key: &str) -> u64 {
    key.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}
pub const PLACE_TRACK: &str = "pl_track";
/// The `kind` of log documents.
pub const KIND_LOG: &str = "log";

/// The fields of the schema, resolved.
#[derive(Clone, Debug, PartialEq)]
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
    pub sdv_x_cm: Field,
    pub sdv_y_cm: Field,
    pub sdv_yaw_mdeg: Field,
    pub place_geom: Field,
    pub place_where: Field,
    pub place_track: Field,
    pub key_hash: Field,
    /// By [`Attribute::index`]; `None` for the attributes that are not per place.
    pub place_values: Vec<Option<Field>>,
}

/// The fast-field name of an attribute's per-place values: `pl_stopped`.
pub fn place_field_name(a: Attribute) -> String {
    format!("pl_{}", a.name())
}

/// What queries read of a place (`pl_where`): bits 0-5 the regions it touches
/// ([`crate::places::Place::regions`]), bit 6 its kind.
pub fn pack_where(p: &crate::places::Place) -> u64 {
    u64::from(p.regions & 0x3f) | (p.kind.code() << 6)
}

/// A place's centre and extent in one value (`pl_geom`, see [`unpack_geom`]): the centre's
/// x and y in the SDV frame (decimetres + 2048, 12 bits each), the extent along and across
/// (decimetres, 10 bits each) and the heading relative to the SDV (whole degrees, 9 bits).
pub fn pack_geom(p: &crate::places::Place) -> u64 {
    let dm = |v: f64, bias: f64, max: f64| ((v * 10.0).round() + bias).clamp(0.0, max) as u64;
    let yaw = p.yaw.to_degrees().rem_euclid(360.0).round() as u64 % 360;
    dm(p.x_m, 2048.0, 4095.0)
        | (dm(p.y_m, 2048.0, 4095.0) << 12)
        | (dm(p.length_m, 0.0, 1023.0) << 24)
        | (dm(p.width_m, 0.0, 1023.0) << 34)
        | (yaw << 44)
}

/// What [`pack_where`] and [`pack_geom`] packed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Geom {
    pub regions: u8,
    pub kind: crate::places::PlaceKind,
    pub x_m: f64,
    pub y_m: f64,
    pub length_m: f64,
    pub width_m: f64,
    pub yaw: f64,
}

/// The regions and kind of a `pl_where` value.
pub fn unpack_where(w: u64) -> (u8, crate::places::PlaceKind) {
    (
        (w & 0x3f) as u8,
        crate::places::PlaceKind::from_code((w >> 6) & 1).unwrap_or(crate::places::PlaceKind::Vehicle),
    )
}

pub fn unpack_geom(geom: u64, where_: u64) -> Geom {
    let bits = |shift: u32, n: u32| (geom >> shift) & ((1 << n) - 1);
    let (regions, kind) = unpack_where(where_);
    Geom {
        regions,
        kind,
        x_m: (bits(0, 12) as f64 - 2048.0) / 10.0,
        y_m: (bits(12, 12) as f64 - 2048.0) / 10.0,
        length_m: bits(24, 10) as f64 / 10.0,
        width_m: bits(34, 10) as f64 / 10.0,
        yaw: (bits(44, 9) as f64).to_radians(),
    }
}

/// The fast-field name of a column: `s_braking_front`, `p_intersection_front`.
pub fn field_name(c: Column) -> String {
    match c {
        Column::Score(a, r) => format!("s_{}_{}", a.name(), r.name()),
        Column::Presence(m, r) => format!("p_{}_{}", m.name(), r.name()),
    }
}

/// The `present` term of the log document of a log without an HD map (no column is named
/// so): searches that need the map leave such logs out.
pub const NO_MAP_TERM: &str = "log:no_map";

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
    let fast_i64 = || NumericOptions::default().set_fast();
    let sdv_x_cm = b.add_i64_field(SDV_X_CM, fast_i64());
    let sdv_y_cm = b.add_i64_field(SDV_Y_CM, fast_i64());
    let sdv_yaw_mdeg = b.add_u64_field(SDV_YAW_MDEG, fast_u64());
    let place_where = b.add_u64_field(PLACE_WHERE, fast_u64());
    let place_geom = b.add_u64_field(PLACE_GEOM, fast_u64());
    let place_track = b.add_u64_field(PLACE_TRACK, fast_u64());
    let key_hash = b.add_u64_field(KEY_HASH, fast_u64());
    let place_values = Attribute::ALL
        .iter()
        .map(|&a| crate::places::is_spatial(a).then(|| b.add_u64_field(&place_field_name(a), fast_u64())))
        .collect();
    let schema = b.build();
    let fields = Fields {
        log_key,
        kind,
        row,
        t_ms,
        n_steps,
        meta,
        present,
        columns,
        sdv_x_cm,
        sdv_y_cm,
        sdv_yaw_mdeg,
        place_geom,
        place_where,
        place_track,
        key_hash,
        place_values,
    };
    (schema, fields)
}

/// The fields of an opened index's schema, checked against [`build`].
pub fn fields(schema: &Schema) -> Result<Fields, String> {
    let get = |name: &str| schema.get_field(name).map_err(|_| format!("the index has no field `{name}`"));
    let columns = Column::all().into_iter().map(|c| get(&field_name(c))).collect::<Result<_, _>>()?;
    let place_values = Attribute::ALL
        .iter()
        .map(|&a| crate::places::is_spatial(a).then(|| get(&place_field_name(a))).transpose())
        .collect::<Result<_, _>>()?;
    Ok(Fields {
        sdv_x_cm: get(SDV_X_CM)?,
        sdv_y_cm: get(SDV_Y_CM)?,
        sdv_yaw_mdeg: get(SDV_YAW_MDEG)?,
        place_geom: get(PLACE_GEOM)?,
        place_where: get(PLACE_WHERE)?,
        place_track: get(PLACE_TRACK)?,
        key_hash: get(KEY_HASH)?,
        place_values,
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
    let fast_i = |name: &str, description: &str| {
        json!({"name": name, "type": "i64", "stored": false, "indexed": false, "fast": true,
               "description": description})
    };
    let fast_array = |name: String, description: String| {
        json!({"name": name, "type": "array<u64>", "stored": false, "indexed": false, "fast": true,
               "description": description})
    };
    fields.push(fast_i(SDV_X_CM, "the SDV's x in the map frame, centimetres"));
    fields.push(fast_i(SDV_Y_CM, "the SDV's y in the map frame, centimetres"));
    fields.push(fast(
        SDV_YAW_MDEG.into(),
        "the SDV's heading in the map frame, millidegrees in [0, 360000)".into(),
    ));
    fields.push(fast_array(
        PLACE_WHERE.into(),
        "per place: the regions it touches and its kind (packed)".into(),
    ));
    fields.push(fast_array(
        PLACE_GEOM.into(),
        "per place: centre and extent in the SDV frame, heading (packed)".into(),
    ));
    fields.push(fast_array(
        PLACE_TRACK.into(),
        "per place: 1 + the track's position in the log's track list".into(),
    ));
    fields.push(fast(
        KEY_HASH.into(),
        "on the log document: a hash of the log's key (the ranking's tie-break)".into(),
    ));
    for &a in Attribute::ALL.iter().filter(|&&a| crate::places::is_spatial(a)) {
        let c = Column::Score(a, crate::labels::Region::Full);
        fields.push(fast_array(place_field_name(a), format!("per place: {a} in steps of {}", step(c))));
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
    use crate::labels::Region;
    use crate::query::plan::compare;
    use crate::query::CmpOp;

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
