//! Fuzz targets (`tests/fuzz_targets/mod.rs`) for the front doors that take user input: the query language, MCAP
//! ingest and the feather tables of `import av2`. Shared by `tests/fuzz.rs` (a fixed number of cases in CI) and `benches/fuzz.rs`
//! (as long as asked, for the long runs).
//!
//! Each case is generated from a seeded RNG, so a failure names the seed that replays it.
//! A target fails on a panic or a broken promise, never on an error: errors are what bad
//! input must produce.

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sdvsearch::geom::{Point, Pose3};
use sdvsearch::labels::{Attribute, Region};
use sdvsearch::log::map::{Intersection, LaneSegment, LaneType, MarkType, TurnDirection};
use sdvsearch::log::read::{read_log, ReadOptions};
use sdvsearch::log::write::{write_log, Compression, WriteOptions};
use sdvsearch::log::*;
use sdvsearch::query::{parse, Plan};
use sdvsearch::tagger::{Tagger, TrackTagger};

/// A query from the language's own words, mostly well-formed, then mutated.
pub fn query_case(rng: &mut ChaCha8Rng) -> String {
    let mut names: Vec<String> = Attribute::ALL.iter().map(|a| a.name().to_string()).collect();
    names.extend(Attribute::ALL.iter().flat_map(|a| a.aliases().iter().map(|s| s.to_string())));
    names.extend(Region::ALL.iter().map(|r| r.name().to_string()));
    names.extend(["4-way", "3way", "speed", "unknown_attr", "frontt"].map(String::from));
    const KEYWORDS: &[&str] =
        &["AND", "OR", "NOT", "IN", "FOR", "THEN", "BEFORE", "AFTER", "WITHIN", "DURING", "WHILE"];
    const OTHER: &[&str] = &[
        "(",
        ")",
        ">",
        ">=",
        "<",
        "<=",
        "0.5",
        "2s",
        "500ms",
        "1.5s",
        "0",
        "99999999999s",
        "=",
        "!",
        "&&",
        "\u{e9}",
        "\t",
    ];
    let n = rng.gen_range(1..24);
    let mut words: Vec<String> = (0..n)
        .map(|_| match rng.gen_range(0..10) {
            0..=3 => names.choose(rng).unwrap().clone(),
            4..=6 => KEYWORDS.choose(rng).unwrap().to_string(),
            _ => OTHER.choose(rng).unwrap().to_string(),
        })
        .collect();
    match rng.gen_range(0..8) {
        // Deep nesting and long chains: the bounds of GRAMMAR.md.
        0 => {
            let depth = rng.gen_range(1..200);
            words = vec!["(".repeat(depth), "stopped".into(), ")".repeat(rng.gen_range(0..=depth))];
        }
        1 => {
            let len = rng.gen_range(1..400);
            words = (0..len).map(|i| if i % 2 == 0 { "braking".into() } else { "AND".into() }).collect();
        }
        2 => words.push("NOT ".repeat(rng.gen_range(1..100))),
        _ => {}
    }
    let mut q = words.join(if rng.gen_bool(0.9) { " " } else { "" });
    // Byte-level damage, kept valid UTF-8 (the CLI takes a String).
    if rng.gen_bool(0.3) && !q.is_empty() {
        let mut b = q.into_bytes();
        for _ in 0..rng.gen_range(1..4) {
            let at = rng.gen_range(0..b.len());
            b[at] = rng.gen_range(0x20..0x7f);
        }
        q = String::from_utf8_lossy(&b).into_owned();
    }
    q
}

/// Parses, prints, reparses and compiles a query: whether it parsed, or what panicked or
/// broke a promise of GRAMMAR.md.
pub fn check_query(q: &str) -> Result<bool, String> {
    let outcome = catch_unwind(|| -> Result<bool, String> {
        let Ok(query) = parse(q) else { return Ok(false) };
        // The canonical form parses back to itself (unless printing it broke a bound).
        let canonical = query.to_string();
        match parse(&canonical) {
            Ok(again) if again.to_string() == canonical => {}
            Ok(again) => return Err(format!("canonical `{canonical}` reparses as `{again}`")),
            Err(e) if q.len() > 1000 || canonical.len() > 4096 || e.to_string().contains("deep") => {}
            Err(e) => return Err(format!("canonical `{canonical}` does not parse: {e}")),
        }
        let plan = Plan::compile(&query);
        let pooled = Plan::compile_pooled(&query);
        let _ = (plan.support(), pooled.support(), plan.attributes());
        Ok(true)
    });
    match outcome {
        Ok(r) => r.map_err(|e| format!("query {q:?}: {e}")),
        Err(_) => Err(format!("query {q:?}: panicked")),
    }
}

/// Small logs in our format, every compression (the seeds the MCAP mutations start from).
pub fn seed_logs(dir: &Path) -> Vec<PathBuf> {
    let log = small_log(6);
    let mut out = Vec::new();
    for (name, compression, chunked) in [
        ("zstd.mcap", Compression::Zstd, true),
        ("lz4.mcap", Compression::Lz4, true),
        ("plain.mcap", Compression::None, true),
        ("unchunked.mcap", Compression::None, false),
    ] {
        let path = dir.join(name);
        let options = WriteOptions { compression, chunked, chunk_size: 16 << 10, ..WriteOptions::default() };
        write_log(&path, &log, &options).expect("the seed log writes");
        out.push(path);
    }
    out.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/real-lidar-pointcloud2.mcap"));
    out
}

fn small_log(frames: usize) -> Log {
    const START: u64 = 1_700_000_000_000_000_000;
    let mut map = HdMap::new("fuzz");
    let line = |y: f64| (0..12).map(|i| Point::new(i as f64 * 10.0 - 40.0, y)).collect::<Vec<_>>();
    map.lane_segments.insert(
        7,
        LaneSegment {
            id: 7,
            is_intersection: false,
            lane_type: LaneType::Vehicle,
            centerline: line(0.0),
            left_lane_boundary: line(1.75),
            right_lane_boundary: line(-1.75),
            left_lane_mark_type: MarkType::SolidWhite,
            right_lane_mark_type: MarkType::DashedWhite,
            successors: vec![],
            predecessors: vec![],
            left_neighbor_id: None,
            right_neighbor_id: None,
            width: 3.5,
            turn_direction: TurnDirection::Straight,
            speed_limit: 13.9,
            intersection_id: None,
        },
    );
    map.intersections.insert(
        1,
        Intersection {
            id: 1,
            polygon: vec![
                Point::new(20.0, -8.0),
                Point::new(36.0, -8.0),
                Point::new(36.0, 8.0),
                Point::new(20.0, 8.0),
            ],
            arm_count: 4,
            has_traffic_light: false,
            lane_segment_ids: vec![7],
        },
    );
    let mut log = Log {
        meta: LogMeta {
            log_id: "fuzz-seed".into(),
            simulator: "handmade".into(),
            network: "fuzz".into(),
            split: "test".into(),
            start_time: START,
            duration: (frames as u64 - 1) * 100_000_000,
            ..LogMeta::default()
        },
        map: Some(map),
        ego_from_lidar: Pose3::from_xyz_yaw(1.0, 0.0, 1.9, 0.0),
        ..Log::default()
    };
    for i in 0..frames {
        let t = START + i as u64 * 100_000_000;
        let points = (0..64).map(|k| [k as f32 * 0.5 - 16.0, (k % 7) as f32 - 3.0, 0.2]).collect();
        log.sweeps.push(Sweep { time: t, points, intensity: Some(vec![0.5; 64]) });
        log.ego_poses.push(EgoPose { time: t, map_from_ego: Pose3::from_xyz_yaw(i as f64, 0.0, 0.0, 0.0) });
        let vehicle = |id: &str, x: f64, is_sdv: bool| ActorState {
            track_id: id.into(),
            class: ActorClass::Vehicle,
            x,
            y: 0.0,
            z: 0.75,
            yaw: 0.0,
            size: [4.5, 1.8, 1.5],
            velocity: [if is_sdv { 10.0 } else { 0.0 }, 0.0],
            is_sdv,
        };
        log.actors.push(ActorFrame {
            time: t,
            actors: vec![vehicle("sdv", i as f64, true), vehicle("veh.1", 15.0, false)],
        });
        let mut tags = BTreeMap::new();
        tags.insert("stopped".to_string(), 1.0);
        log.tags
            .push(TagFrame { timestamp_ns: t, actors: vec![ActorTags { track_id: "veh.1".into(), tags }] });
    }
    log
}

/// A seed file damaged the ways files get damaged (and the ways attackers damage them).
pub fn damaged(rng: &mut ChaCha8Rng, seed: &[u8]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for _ in 0..rng.gen_range(1..4) {
        if b.is_empty() {
            break;
        }
        let at = rng.gen_range(0..b.len());
        match rng.gen_range(0..7) {
            0 => b[at] ^= 1 << rng.gen_range(0..8),
            1 => b.truncate(at),
            2 => {
                // A length or count field set to a huge or off-by-some value.
                let v: u64 = *[u64::MAX, 1 << 40, 1 << 31, 0, 1].choose(rng).unwrap();
                let end = (at + 8).min(b.len());
                b[at..end].copy_from_slice(&v.to_le_bytes()[..end - at]);
            }
            3 => {
                let n = rng.gen_range(1..64).min(b.len() - at);
                b.drain(at..at + n);
            }
            4 => {
                let junk: Vec<u8> = (0..rng.gen_range(1..64)).map(|_| rng.gen()).collect();
                b.splice(at..at, junk);
            }
            5 => {
                // A slice of the file repeated (a record or chunk seen twice).
                let n = rng.gen_range(1..4096).min(b.len() - at);
                let copy = b[at..at + n].to_vec();
                let to = rng.gen_range(0..b.len());
                b.splice(to..to, copy);
            }
            _ => {
                let n = rng.gen_range(1..16).min(b.len() - at);
                b[at..at + n].fill(0xFF);
            }
        }
    }
    b
}

/// Reads a damaged file as `index build` would (the log, then the track tagger and pooling
/// on what was read): whether it read, or what panicked or broke the promise of one error
/// line naming the file.
pub fn check_mcap(bytes: &[u8], path: &Path) -> Result<bool, String> {
    std::fs::write(path, bytes).map_err(|e| e.to_string())?;
    let outcome = catch_unwind(AssertUnwindSafe(|| -> Result<bool, String> {
        match read_log(path, &ReadOptions::default()) {
            Err(e) => {
                let line = e.to_string();
                if line.contains('\n') || !line.starts_with(&path.display().to_string()) {
                    return Err(format!("error is not one line naming the file: {line:?}"));
                }
                Ok(false)
            }
            Ok(log) => {
                let tagger = TrackTagger::default();
                if let Ok(frames) = tagger.tag(&log) {
                    let _ = sdvsearch::pool::pool_log(
                        &tagger.grid(),
                        &frames,
                        log.map.as_ref(),
                        tagger.vehicle_threshold(),
                    );
                }
                Ok(true)
            }
        }
    }));
    outcome.unwrap_or_else(|_| Err("panicked".to_string()))
}

/// The case seed of case `i` of a run from `seed`.
fn case_seed(seed: u64, i: u64) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(i)
}

/// What a run did: cases run, cases the target accepted (parsed, read), failures (case
/// seed and what).
pub struct Run {
    pub cases: u64,
    pub accepted: u64,
    pub failures: Vec<String>,
}

/// Runs the query target for `cases` cases (or until `deadline`) from `seed`.
pub fn run_queries(seed: u64, cases: u64, deadline: Option<std::time::Instant>) -> Run {
    run_cases("query", seed, cases, deadline, |rng| check_query(&query_case(rng)))
}

/// Runs `case` on the RNG of each case seed from `seed`, `cases` times or until `deadline`:
/// `Ok(true)` for an accepted input, `Ok(false)` for one refused as it should be, `Err` for
/// a failure (named `{target} case {seed}`).
fn run_cases(
    target: &str,
    seed: u64,
    cases: u64,
    deadline: Option<std::time::Instant>,
    mut case: impl FnMut(&mut ChaCha8Rng) -> Result<bool, String>,
) -> Run {
    let mut failures = Vec::new();
    let (mut n, mut accepted) = (0, 0);
    while n < cases && deadline.is_none_or(|d| std::time::Instant::now() < d) {
        let id = case_seed(seed, n);
        match case(&mut ChaCha8Rng::seed_from_u64(id)) {
            Ok(ok) => accepted += u64::from(ok),
            Err(e) => failures.push(format!("{target} case {id}: {e}")),
        }
        n += 1;
    }
    Run { cases: n, accepted, failures }
}

/// Runs the MCAP target likewise, writing its cases under `work`.
pub fn run_mcap(seed: u64, cases: u64, deadline: Option<std::time::Instant>, work: &Path) -> Run {
    let seeds: Vec<Vec<u8>> = seed_logs(work).iter().map(|p| std::fs::read(p).unwrap()).collect();
    let target = work.join("case.mcap");
    run_cases("mcap", seed, cases, deadline, |rng| {
        let from = seeds.choose(rng).unwrap();
        check_mcap(&damaged(rng, from), &target)
    })
}

/// Feather files in the shapes AV2's have, written by arrow-ipc: a sweep's float columns and
/// small integers, timestamps, and strings plain and dictionary-encoded, in two record batches,
/// uncompressed, LZ4 and ZSTD.
pub fn feather_seeds() -> Vec<Vec<u8>> {
    use arrow_array::types::Int32Type;
    use arrow_array::{
        ArrayRef, DictionaryArray, Float32Array, Int64Array, RecordBatch, StringArray, UInt8Array,
    };
    use arrow_ipc::writer::{FileWriter, IpcWriteOptions};
    use arrow_schema::{DataType, Field, Schema};
    use std::sync::Arc;
    let schema = Arc::new(Schema::new(vec![
        Field::new("x", DataType::Float32, false),
        Field::new("intensity", DataType::UInt8, false),
        Field::new("timestamp_ns", DataType::Int64, false),
        Field::new("category", DataType::Utf8, false),
        Field::new(
            "track_uuid",
            DataType::Dictionary(Box::new(DataType::Int32), Box::new(DataType::Utf8)),
            false,
        ),
    ]));
    let batch = |offset: usize, n: usize| {
        let columns: Vec<ArrayRef> = vec![
            Arc::new(Float32Array::from_iter_values((0..n).map(|i| (offset + i) as f32 * 0.25))),
            Arc::new(UInt8Array::from_iter_values((0..n).map(|i| (i % 255) as u8))),
            Arc::new(Int64Array::from_iter_values((0..n).map(|i| 315_973_157_959_879_000 + i as i64))),
            Arc::new(StringArray::from_iter_values((0..n).map(|i| ["REGULAR_VEHICLE", "PEDESTRIAN"][i % 2]))),
            Arc::new(DictionaryArray::<Int32Type>::from_iter((0..n).map(|i| ["a", "b", "c"][i % 3]))),
        ];
        RecordBatch::try_new(schema.clone(), columns).unwrap()
    };
    [None, Some(arrow_ipc::CompressionType::LZ4_FRAME), Some(arrow_ipc::CompressionType::ZSTD)]
        .into_iter()
        .map(|compression| {
            let options = IpcWriteOptions::default().try_with_compression(compression).unwrap();
            let mut out = Vec::new();
            let mut w = FileWriter::try_new_with_options(&mut out, &schema, options).unwrap();
            w.write(&batch(0, 300)).unwrap();
            w.write(&batch(300, 200)).unwrap();
            w.finish().unwrap();
            drop(w);
            out
        })
        .collect()
}

/// Reads a damaged feather file as `import av2` does (the table, then every column as the
/// importer asks for it): whether it read, or what panicked or broke the promise of one
/// error line naming the file.
pub fn check_feather(bytes: &[u8]) -> Result<bool, String> {
    use sdvsearch::import::feather::Table;
    let path = Path::new("case.feather");
    let outcome = catch_unwind(AssertUnwindSafe(|| -> Result<bool, String> {
        let read = Table::from_bytes(path, bytes.to_vec()).and_then(|t| {
            t.f64s("x")?;
            t.f32s("intensity")?;
            t.u64s("timestamp_ns")?;
            t.strings("track_uuid")?;
            t.strings("category").map(|_| ())
        });
        match read {
            Ok(()) => Ok(true),
            Err(e) => {
                let line = e.to_string();
                if line.contains('\n') || !line.starts_with("case.feather: ") {
                    return Err(format!("error is not one line naming the file: {line:?}"));
                }
                Ok(false)
            }
        }
    }));
    outcome.unwrap_or_else(|_| Err("panicked".to_string()))
}

/// Runs the feather target likewise.
pub fn run_feather(seed: u64, cases: u64, deadline: Option<std::time::Instant>) -> Run {
    let seeds = feather_seeds();
    run_cases("feather", seed, cases, deadline, |rng| {
        let from = seeds.choose(rng).unwrap();
        check_feather(&damaged(rng, from))
    })
}
