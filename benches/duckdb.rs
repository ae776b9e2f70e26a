//! A split against the same data in Parquet, queried by DuckDB: bytes on disk and query
//! latency, side by side in one run.
//!
//! `cargo bench --bench duckdb`: the synthetic fleet of `benches/search.rs` (4,000 logs x
//! 250 timesteps = 1,000,000 timesteps; `SDVSEARCH_DUCKDB_LOGS=40000` for 10,000,000) is
//! written once as a finished split (`write_scored` with a shard: one segment) and once as
//! two Parquet tables with zstd (through Arrow IPC and pyarrow, `benches/duckdb_helper.py`):
//!
//! - `steps`: a row per timestep: log, `t_ms`, the SDV's pose and the 126 score and
//!   presence columns, each holding the very integer the index stores (quantized as the
//!   index quantizes);
//! - `places`: a row per place: log, `t_ms`, kind, regions, packed geometry, track and the
//!   17 per-place values, again the index's integers.
//!
//! The queries are the three per-place compositions of the search bench and one pooled
//! query, written in SQL with the index's semantics (per-place products, the default test
//! `> 0.5`, frames at or above the minimum score, spans merged over gaps of 0.5 s, a span's
//! score the mean of its frames): DuckDB must return exactly the index's spans (checked)
//! before anything is timed. Each query then runs on both in turn, the two alternating which
//! goes first; p50/p99 of each and their ratio.
//!
//! `SDVSEARCH_BENCH_DIR=DIR` keeps the split and the Parquet files there and reuses them.
//! Needs `duckdb` and `pyarrow` (`scripts/install-deps.sh`).

#[path = "common/synthetic.rs"]
mod synthetic;

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Instant;

use arrow_array::{ArrayRef, Int64Array, RecordBatch, UInt32Array, UInt64Array, UInt8Array};
use arrow_ipc::writer::{FileWriter, IpcWriteOptions};
use arrow_schema::{DataType, Field, Schema};
use sdvsearch::index::schema::{field_name, pack_geom, pack_where, place_field_name, quantize, step};
use sdvsearch::index::{index_stats, write_scored, ScoredLog, SearchOptions, Searcher, Shard};
use sdvsearch::labels::{Attribute, AttributeKind, Region};
use sdvsearch::places::{is_spatial, region_bit, PlaceKind};
use sdvsearch::pool::Column;
use sdvsearch::query::eval::{DEFAULT_MAX_GAP_MS, DEFAULT_MIN_SCORE};
use sdvsearch::query::Plan;
use synthetic::{bench_root, env_count, generate, percentile, FRAME_NS, QUERIES, STEPS};

// The allocator of the `sdvsearch` binary, so that the index is timed as users run it.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const COMMIT_EVERY: usize = 200;
const BATCH_LOGS: usize = 200;
const WARMUP: usize = 3;
const REPS: usize = 30;
const HELPER: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/duckdb_helper.py");

/// The spatial attributes, in the order of the `places` table's value columns.
fn place_attributes() -> Vec<Attribute> {
    Attribute::ALL.iter().copied().filter(|&a| is_spatial(a)).collect()
}

/// Whether a column's quantized values fit a byte (probabilities and presence do).
fn narrow(c: Column) -> bool {
    match c {
        Column::Presence(..) => true,
        Column::Score(a, _) => a.kind() == AttributeKind::Discrete,
    }
}

/// Rows of the two tables, gathered a batch of logs at a time.
#[derive(Default)]
struct Rows {
    s_log: Vec<u32>,
    s_t: Vec<u32>,
    s_pose: [Vec<i64>; 3],
    s_cols: Vec<Vec<u64>>,
    p_log: Vec<u32>,
    p_t: Vec<u32>,
    p_kind: Vec<u8>,
    p_regions: Vec<u8>,
    p_geom: Vec<u64>,
    p_track: Vec<u32>,
    p_values: Vec<Vec<u8>>,
}

impl Rows {
    fn new(columns: usize, attributes: usize) -> Rows {
        Rows {
            s_cols: vec![Vec::new(); columns],
            p_values: vec![Vec::new(); attributes],
            ..Default::default()
        }
    }
}

struct Tables {
    columns: Vec<Column>,
    attributes: Vec<Attribute>,
    steps: FileWriter<std::fs::File>,
    places: FileWriter<std::fs::File>,
    rows: Rows,
    logs_in_batch: usize,
}

fn steps_schema(columns: &[Column]) -> Schema {
    let mut f = vec![
        Field::new("log", DataType::UInt32, false),
        Field::new("t_ms", DataType::UInt32, false),
        Field::new("sdv_x_cm", DataType::Int64, false),
        Field::new("sdv_y_cm", DataType::Int64, false),
        Field::new("sdv_yaw_mdeg", DataType::Int64, false),
    ];
    for &c in columns {
        let t = if narrow(c) { DataType::UInt8 } else { DataType::UInt32 };
        f.push(Field::new(field_name(c), t, false));
    }
    Schema::new(f)
}

fn places_schema(attributes: &[Attribute]) -> Schema {
    let mut f = vec![
        Field::new("log", DataType::UInt32, false),
        Field::new("t_ms", DataType::UInt32, false),
        Field::new("kind", DataType::UInt8, false),
        Field::new("regions", DataType::UInt8, false),
        Field::new("geom", DataType::UInt64, false),
        Field::new("track", DataType::UInt32, false),
    ];
    for &a in attributes {
        f.push(Field::new(place_field_name(a), DataType::UInt8, false));
    }
    Schema::new(f)
}

impl Tables {
    fn create(dir: &Path) -> Tables {
        let columns = Column::all();
        let attributes = place_attributes();
        let opts =
            IpcWriteOptions::default().try_with_compression(Some(arrow_ipc::CompressionType::ZSTD)).unwrap();
        let open = |name: &str, schema: &Schema| {
            let file = std::fs::File::create(dir.join(name)).unwrap();
            FileWriter::try_new_with_options(file, schema, opts.clone()).unwrap()
        };
        let rows = Rows::new(columns.len(), attributes.len());
        Tables {
            steps: open("steps.arrow", &steps_schema(&columns)),
            places: open("places.arrow", &places_schema(&attributes)),
            columns,
            attributes,
            rows,
            logs_in_batch: 0,
        }
    }

    /// Adds log `n`, quantized and packed as `write_scored` writes it.
    fn push(&mut self, n: usize, log: &ScoredLog) {
        let r = &mut self.rows;
        // Tracks are numbered in order of first appearance, 1-based, as the index does.
        let mut tracks: Vec<String> = Vec::new();
        for (k, frame) in log.frames.iter().enumerate() {
            let t = (k as u64 * FRAME_NS / 1_000_000) as u32;
            r.s_log.push(n as u32);
            r.s_t.push(t);
            let cm = |v: f64| (v * 100.0).round() as i64;
            r.s_pose[0].push(cm(frame.sdv.x));
            r.s_pose[1].push(cm(frame.sdv.y));
            r.s_pose[2]
                .push((frame.sdv.yaw.to_degrees().rem_euclid(360.0) * 1000.0).round() as i64 % 360_000);
            for (c, col) in self.columns.iter().zip(&mut r.s_cols) {
                col.push(quantize(*c, frame.get(*c)));
            }
            for p in &frame.places {
                r.p_log.push(n as u32);
                r.p_t.push(t);
                let w = pack_where(p);
                r.p_kind.push((w >> 6) as u8);
                r.p_regions.push((w & 0x3f) as u8);
                r.p_geom.push(pack_geom(p));
                r.p_track.push(p.track_id.as_ref().map_or(0, |id| {
                    let at = tracks.iter().position(|x| x == id).unwrap_or_else(|| {
                        tracks.push(id.clone());
                        tracks.len() - 1
                    });
                    at as u32 + 1
                }));
                for (&a, col) in self.attributes.iter().zip(&mut r.p_values) {
                    col.push(quantize(Column::Score(a, Region::Full), p.value(a)) as u8);
                }
            }
        }
        self.logs_in_batch += 1;
        if self.logs_in_batch == BATCH_LOGS {
            self.flush();
        }
    }

    fn flush(&mut self) {
        if self.logs_in_batch == 0 {
            return;
        }
        let r = std::mem::take(&mut self.rows);
        let u32s = |v: Vec<u32>| Arc::new(UInt32Array::from(v)) as ArrayRef;
        let u8s = |v: Vec<u8>| Arc::new(UInt8Array::from(v)) as ArrayRef;
        let mut steps: Vec<ArrayRef> = vec![u32s(r.s_log), u32s(r.s_t)];
        for v in r.s_pose {
            steps.push(Arc::new(Int64Array::from(v)));
        }
        for (c, v) in self.columns.iter().zip(r.s_cols) {
            steps.push(if narrow(*c) {
                u8s(v.into_iter().map(|q| q as u8).collect())
            } else {
                u32s(v.into_iter().map(|q| q as u32).collect())
            });
        }
        let schema = Arc::new(steps_schema(&self.columns));
        self.steps.write(&RecordBatch::try_new(schema, steps).unwrap()).unwrap();
        let mut places: Vec<ArrayRef> = vec![
            u32s(r.p_log),
            u32s(r.p_t),
            u8s(r.p_kind),
            u8s(r.p_regions),
            Arc::new(UInt64Array::from(r.p_geom)),
            u32s(r.p_track),
        ];
        places.extend(r.p_values.into_iter().map(u8s));
        let schema = Arc::new(places_schema(&self.attributes));
        self.places.write(&RecordBatch::try_new(schema, places).unwrap()).unwrap();
        self.rows = Rows::new(self.columns.len(), self.attributes.len());
        self.logs_in_batch = 0;
    }

    fn finish(mut self) {
        self.flush();
        self.steps.finish().unwrap();
        self.places.finish().unwrap();
    }
}

/// SQL for a stored integer read back as the index reads it: `q * step / 2` in f64, as f32.
fn value(column_sql: &str, c: Column) -> String {
    format!("(CAST({column_sql} AS DOUBLE) * {:?}::DOUBLE / 2.0)::FLOAT", f64::from(step(c)))
}

/// SQL for the default test (`> 0.5`) on a value: the value where it passes, else 0.
fn test(v: &str) -> String {
    format!("(CASE WHEN {v}::DOUBLE > {:?}::DOUBLE THEN {v} ELSE 0::FLOAT END)", 0.5 + 1e-6)
}

/// The spans of the frames of `frames` (log, t_ms, s), merged and ranked as the index does.
fn spans_sql(frames: &str) -> String {
    let period = FRAME_NS / 1_000_000;
    format!(
        "WITH f AS ({frames}),
         hit AS (SELECT log, t_ms, s FROM f WHERE s >= {min:?}::FLOAT),
         runs AS (SELECT *, CASE WHEN lag(t_ms) OVER w IS NULL
                                   OR t_ms - lag(t_ms) OVER w - {period} > {gap} THEN 1 ELSE 0 END AS new
                  FROM hit WINDOW w AS (PARTITION BY log ORDER BY t_ms)),
         ids AS (SELECT *, sum(new) OVER (PARTITION BY log ORDER BY t_ms) AS span FROM runs)
         SELECT log, min(t_ms) AS start_ms, max(t_ms) + {period} AS end_ms, avg(s) AS score
         FROM ids GROUP BY log, span
         ORDER BY score DESC, end_ms - start_ms DESC, log, start_ms",
        min = DEFAULT_MIN_SCORE,
        gap = DEFAULT_MAX_GAP_MS,
    )
}

/// A per-place `(a AND b) IN region` (`NOT b` when `negate`) at vehicle places.
fn per_place_sql(a: Attribute, b: Attribute, negate: bool, region: Region) -> String {
    let col = |x: Attribute| value(&place_field_name(x), Column::Score(x, Region::Full));
    let (ta, tb) = (test(&col(a)), test(&col(b)));
    let tb = if negate { format!("(1::FLOAT - {tb})") } else { tb };
    spans_sql(&format!(
        "SELECT log, t_ms, max({ta} * {tb}) AS s FROM places
         WHERE kind = {vehicle} AND (regions & {bit}) <> 0 GROUP BY log, t_ms",
        vehicle = PlaceKind::Vehicle.code(),
        bit = region_bit(region),
    ))
}

/// A pooled `a IN region`: the score column alone.
fn pooled_sql(a: Attribute, region: Region) -> String {
    let c = Column::Score(a, region);
    spans_sql(&format!("SELECT log, t_ms, {} AS s FROM steps", test(&value(&field_name(c), c))))
}

/// The bench's queries: the search bench's query text and the same question in SQL.
fn queries() -> Vec<(&'static str, &'static str, String)> {
    use Attribute::*;
    let q = |i: usize, sql: String| (QUERIES[i].0, QUERIES[i].1, sql);
    vec![
        q(0, per_place_sql(BlockedBy, FourWay, false, Region::Front)),
        q(1, per_place_sql(RightTurn, ThreeWay, false, Region::Front)),
        q(2, per_place_sql(Stopped, Parked, true, Region::Front)),
        q(3, pooled_sql(BrakingFor, Region::Front)),
    ]
}

/// The DuckDB side: a `duckdb_helper.py serve` process.
struct Duck {
    child: std::process::Child,
    out: BufReader<std::process::ChildStdout>,
}

impl Duck {
    fn start(dir: &Path) -> (Duck, serde_json::Value) {
        let mut child = Command::new("python3")
            .arg(HELPER)
            .arg("serve")
            .arg(dir)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("python3");
        let mut out = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        out.read_line(&mut line).unwrap();
        let ready: serde_json::Value = serde_json::from_str(&line).unwrap_or_else(|_| {
            panic!("{HELPER} serve did not start (is duckdb installed? scripts/install-deps.sh)")
        });
        (Duck { child, out }, ready)
    }

    /// Runs `sql`: (DuckDB's milliseconds, the rows).
    fn run(&mut self, sql: &str) -> (f64, Vec<serde_json::Value>) {
        let stdin = self.child.stdin.as_mut().unwrap();
        writeln!(stdin, "{}", serde_json::json!({ "sql": sql })).unwrap();
        stdin.flush().unwrap();
        let mut line = String::new();
        self.out.read_line(&mut line).unwrap();
        let v: serde_json::Value = serde_json::from_str(&line).expect("an answer from duckdb_helper.py");
        (v["ms"].as_f64().unwrap(), v["rows"].as_array().unwrap().clone())
    }
}

impl Drop for Duck {
    fn drop(&mut self) {
        drop(self.child.stdin.take());
        let _ = self.child.wait();
    }
}

/// A span as (log, start ms, end ms, score), sorted: the two sides rank ties by different
/// keys (the index by a hash of the log's key), so they are compared as sets.
type Span = (u32, u64, u64, f64);

fn sorted(mut v: Vec<Span>) -> Vec<Span> {
    v.sort_by_key(|s| (s.0, s.1));
    v
}

fn same_spans(a: &[Span], b: &[Span]) -> bool {
    a.len() == b.len()
        && a.iter().zip(b).all(|(x, y)| x.0 == y.0 && x.1 == y.1 && x.2 == y.2 && (x.3 - y.3).abs() < 1e-5)
}

fn main() {
    let logs = env_count("SDVSEARCH_DUCKDB_LOGS", 4_000);
    let (_temp, root) = bench_root(&format!("duckdb-{logs}"));
    let split = root.join("split");
    let timesteps = logs * STEPS;
    println!("{logs} logs x {STEPS} timesteps = {timesteps} timesteps, at {}", root.display());
    let parquet = [root.join("steps.parquet"), root.join("places.parquet")];
    if sdvsearch::index::Manifest::read(&split).unwrap().is_none() || !parquet.iter().all(|p| p.is_file()) {
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let t = Instant::now();
        let mut tables = Tables::create(&root);
        let scored = (0..logs).map(|n| {
            let log = generate(n);
            tables.push(n, &log);
            log
        });
        let shard = Shard { index: 0, count: 1 };
        write_scored(&split, "track", Attribute::ALL, scored, COMMIT_EVERY, Some(shard)).unwrap();
        tables.finish();
        println!("writing the split and the Arrow files: {:.1} s", t.elapsed().as_secs_f64());
        let t = Instant::now();
        let status = Command::new("python3").arg(HELPER).arg("convert").arg(&root).status().unwrap();
        assert!(status.success(), "{HELPER} convert failed");
        println!("Arrow to Parquet: {:.1} s", t.elapsed().as_secs_f64());
        for name in ["steps.arrow", "places.arrow"] {
            std::fs::remove_file(root.join(name)).unwrap();
        }
    } else {
        println!("reusing the split and the Parquet files there");
    }

    // Sizes.
    let st = index_stats(&split).unwrap();
    let per = |b: u64| b as f64 / timesteps as f64;
    let out = Command::new("python3").arg(HELPER).arg("sizes").arg(&root).output().unwrap();
    assert!(out.status.success(), "{HELPER} sizes: {}", String::from_utf8_lossy(&out.stderr));
    let sizes: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let (steps_cols, places_cols) = (&sizes["steps"]["columns"], &sizes["places"]["columns"]);
    let sum = |m: &serde_json::Value, pred: &dyn Fn(&str) -> bool| -> u64 {
        m.as_object().unwrap().iter().filter(|(k, _)| pred(k)).map(|(_, v)| v.as_u64().unwrap()).sum()
    };
    let score_cols = sum(steps_cols, &|k| k.starts_with("s_") || k.starts_with("p_"));
    let places_all = sum(places_cols, &|_| true);
    let pose = sum(steps_cols, &|k| k.starts_with("sdv_"));
    let files = sizes["steps"]["bytes"].as_u64().unwrap() + sizes["places"]["bytes"].as_u64().unwrap();
    println!("\nBytes per timestep ({} places per timestep):", st.places as f64 / timesteps as f64);
    println!("| part | split | Parquet (zstd) | split / Parquet |");
    println!("|---|---:|---:|---:|");
    let row = |what: &str, a: f64, b: f64| println!("| {what} | {a:.2} | {b:.2} | {:.2}x |", a / b);
    row("score and presence columns", per(st.score_bytes), per(score_cols));
    row("places (and the SDV's pose)", per(st.place_bytes), per(places_all + pose));
    row(
        "the rest (split: row, t_ms, terms, postings, store; Parquet: log, t_ms, footers)",
        per(st.disk_bytes - st.score_bytes - st.place_bytes),
        per(files - score_cols - places_all - pose),
    );
    row("whole", per(st.disk_bytes), per(files));
    let top = |m: Vec<(String, u64)>| -> String {
        let mut m = m;
        m.sort_by_key(|x| std::cmp::Reverse(x.1));
        m.iter().take(10).map(|(k, v)| format!("{k} {:.2}", per(*v))).collect::<Vec<_>>().join(", ")
    };
    println!(
        "\nLargest parts of the split (B per timestep): {}",
        top(st.field_bytes.clone().into_iter().collect())
    );
    let columns = |m: &serde_json::Value, table: &str| -> Vec<(String, u64)> {
        m.as_object().unwrap().iter().map(|(k, v)| (format!("{table}.{k}"), v.as_u64().unwrap())).collect()
    };
    let mut all = columns(steps_cols, "steps");
    all.extend(columns(places_cols, "places"));
    println!("Largest Parquet columns (B per timestep): {}", top(all));

    // Latency.
    let searcher = Searcher::open(&split).unwrap();
    let (mut duck, ready) = Duck::start(&root);
    let queries = queries();
    let plans: Vec<Plan> =
        queries.iter().map(|(_, q, _)| Plan::compile(&sdvsearch::query::parse(q).unwrap())).collect();
    let opts = SearchOptions::default();
    let ours = |plan: &Plan| -> Vec<Span> {
        let r = searcher.search(plan, &opts).unwrap();
        r.hits
            .iter()
            .map(|h| {
                let key = searcher.log(h.log).unwrap().key;
                let n: u32 = key.trim_start_matches("/bench/log-").trim_end_matches(".mcap").parse().unwrap();
                (n, h.span.start_ms, h.span.end_ms, f64::from(h.span.score))
            })
            .collect()
    };
    let theirs = |rows: &[serde_json::Value]| -> Vec<Span> {
        rows.iter()
            .map(|r| {
                let r = r.as_array().unwrap();
                (
                    r[0].as_u64().unwrap() as u32,
                    r[1].as_u64().unwrap(),
                    r[2].as_u64().unwrap(),
                    r[3].as_f64().unwrap(),
                )
            })
            .collect()
    };
    let mut same = Vec::new();
    for ((name, _, sql), plan) in queries.iter().zip(&plans) {
        let (a, b) = (sorted(ours(plan)), sorted(theirs(&duck.run(sql).1)));
        let ok = same_spans(&a, &b);
        if !ok {
            let first = a.iter().zip(&b).position(|(x, y)| x != y);
            eprintln!(
                "{name}: sdvsearch {} spans, DuckDB {}; first difference at {first:?}",
                a.len(),
                b.len()
            );
        }
        assert!(ok, "{name}: DuckDB's spans differ from the index's");
        same.push(a.len());
    }
    let mut times = vec![[Vec::new(), Vec::new()]; queries.len()];
    for rep in 0..WARMUP + REPS {
        for (q, ((_, _, sql), plan)) in queries.iter().zip(&plans).enumerate() {
            for k in 0..2 {
                let which = (k + rep) % 2;
                let ms = if which == 0 {
                    let t = Instant::now();
                    std::hint::black_box(searcher.search(plan, &opts).unwrap());
                    t.elapsed().as_secs_f64() * 1e3
                } else {
                    duck.run(sql).0
                };
                if rep >= WARMUP {
                    times[q][which].push(ms);
                }
            }
        }
    }
    println!(
        "\n{WARMUP} warm-up + {REPS} timed repetitions per query, the two alternating; sdvsearch on {} threads, DuckDB {} on {} threads over the Parquet files",
        rayon::current_num_threads(),
        ready["duckdb"].as_str().unwrap_or("?"),
        ready["threads"]
    );
    println!(
        "| query | sdvsearch p50 / p99 | DuckDB p50 / p99 | DuckDB / sdvsearch (p50) | spans (identical) |"
    );
    println!("|---|---:|---:|---:|---:|");
    for (q, (_, text, _)) in queries.iter().enumerate() {
        let p = |k: usize, x: f64| percentile(times[q][k].clone(), x);
        println!(
            "| `{text}` | {:.2} / {:.2} ms | {:.2} / {:.2} ms | {:.1}x | {} |",
            p(0, 0.5),
            p(0, 0.99),
            p(1, 0.5),
            p(1, 0.99),
            p(1, 0.5) / p(0, 0.5),
            same[q]
        );
    }
}
