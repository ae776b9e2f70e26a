//! Index build throughput and query latency on a synthetic fleet of 1,000,000 timesteps
//! (4,000 logs x 250 timesteps: 25 s at 10 Hz), against a brute-force baseline that
//! evaluates the same plans on every log from scores held in memory.
//!
//! `cargo bench --bench search`. The scores are generated, not tagged: episodes of each
//! discrete attribute (a Poisson number per log, 1-6 s, in a consistent set of regions),
//! intersections as long episodes, densities as slowly varying counts, speed as a smooth
//! value; deterministic from [`SEED`]. The index goes to a temporary directory, or to
//! `SDVSEARCH_BENCH_DIR` (kept; an index already there is reused and the build is not
//! timed).
//!
//! Figures:
//! - build: timesteps/s of `write_scored` (storage alone: no tagging; generating the scores
//!   is timed separately and subtracted), score and disk bytes per timestep, segments;
//! - each query: `Searcher::search` p50/p99 over interleaved repetitions, hits and logs
//!   evaluated; brute force (`score_frames` + `spans` on every log, hits ranked the same
//!   way) p50/p99 and its ratio to the index; the two hit sets are compared.

use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Poisson};
use sdvsearch::index::{index_stats, write_scored, IndexedLog, ScoredLog, SearchOptions, Searcher};
use sdvsearch::labels::{Attribute, Region};
use sdvsearch::places::{region_bit, Place, PlaceKind};
use sdvsearch::pool::{Column, FrameScores};
use sdvsearch::query::eval::{
    score_frames_brute_force, spans, HitSpan, LogSeries, PlaceRows, PlaceSource, SpanOptions,
};
use sdvsearch::query::Plan;

const LOGS: usize = 4_000;
const STEPS: usize = 250;
const FRAME_NS: u64 = 100_000_000;
const SEED: u64 = 0x5d5e_a2c4_2020;
const COMMIT_EVERY: usize = 200;
const WARMUP: usize = 5;
const REPS: usize = 100;
/// Where the index goes when set (kept after the run).
const DIR_ENV: &str = "SDVSEARCH_BENCH_DIR";

const QUERIES: [(&str, &str); 7] = [
    ("per place: gridlock", "(blocked_by AND four_way) IN front"),
    ("per place: turn at a 3-way", "(right_turn AND three_way) IN front"),
    ("per place: AND NOT", "(stopped AND NOT parked) IN front"),
    ("one attribute", "braking_for IN front"),
    ("THEN WITHIN", "braking IN front THEN stopped IN front WITHIN 5s"),
    ("FOR", "blocked_by IN front FOR 2s"),
    // A log-level support (THEN) one of whose parts matches no frame: answered without
    // visiting the other part's logs.
    ("THEN, no candidates", "causes_sdv_blocked IN behind THEN stopped WITHIN 5s"),
];

/// Vehicles in view that carry no episode: a log's background traffic.
const BACKGROUND_VEHICLES: usize = 10;

/// The fixed regions relative to the SDV (the map regions depend on the map).
const FIXED: [Region; 3] = [Region::Front, Region::Behind, Region::Around];

/// Episodes of a vehicle attribute: Poisson mean per log, length range in frames, and
/// the probability of each fixed region (front, behind, around).
struct Profile {
    attr: Attribute,
    mean: f64,
    frames: (usize, usize),
    regions: [f64; 3],
}

const fn p(attr: Attribute, mean: f64, frames: (usize, usize), regions: [f64; 3]) -> Profile {
    Profile { attr, mean, frames, regions }
}

/// Common (keeping_lane, stopped), ordinary (braking, parked) and rare (lane changes,
/// the SDV-causal set) attributes.
const VEHICLE: [Profile; 14] = [
    p(Attribute::Parked, 1.5, (30, 60), [0.4, 0.3, 0.3]),
    p(Attribute::Stopped, 2.5, (10, 60), [0.5, 0.4, 0.3]),
    p(Attribute::Braking, 1.5, (10, 40), [0.6, 0.4, 0.3]),
    p(Attribute::KeepingLane, 4.0, (20, 60), [0.6, 0.5, 0.4]),
    p(Attribute::RightTurn, 0.6, (20, 50), [0.5, 0.3, 0.4]),
    p(Attribute::LeftTurn, 0.5, (20, 50), [0.5, 0.3, 0.4]),
    p(Attribute::RightLaneChange, 0.2, (20, 50), [0.5, 0.4, 0.5]),
    p(Attribute::LeftLaneChange, 0.2, (20, 50), [0.5, 0.4, 0.5]),
    p(Attribute::BlockedBy, 0.5, (15, 60), [0.6, 0.4, 0.3]),
    p(Attribute::BrakingFor, 0.7, (10, 40), [0.6, 0.4, 0.3]),
    p(Attribute::CausesBlocked, 0.5, (15, 60), [0.6, 0.4, 0.3]),
    p(Attribute::CausesBraking, 0.7, (10, 40), [0.6, 0.4, 0.3]),
    p(Attribute::CausesSdvBlocked, 0.2, (15, 60), [0.9, 0.0, 0.5]),
    p(Attribute::CausesSdvBraking, 0.3, (10, 40), [0.9, 0.0, 0.5]),
];

/// An intersection (`kind` three_way or four_way) or a mid-block crosswalk (`kind` None)
/// the SDV passes: in front first, then around, then behind.
struct Site {
    kind: Option<Attribute>,
    start: usize,
    end: usize,
    crosswalk: bool,
}

impl Site {
    /// Which fixed regions the site is in at frame `t` (front, behind, around).
    fn phase(&self, t: usize) -> [bool; 3] {
        let u = (t - self.start) as f64 / (self.end - self.start) as f64;
        [u < 0.6, u >= 0.5, (0.2..0.8).contains(&u)]
    }
}

/// One log's columns, column-major while generating: `v[slot][frame]`, and its places.
struct Gen {
    rng: ChaCha8Rng,
    v: Vec<Vec<f32>>,
    in_intersection: Vec<bool>,
    in_crosswalk: Vec<bool>,
    /// The site's kind at each frame (three_way, four_way), if an intersection.
    kind: Vec<Option<Attribute>>,
    /// Per frame: (vehicle id, place).
    places: Vec<Vec<(usize, Place)>>,
    vehicles: usize,
}

fn region_bits(regions: &[Region]) -> u8 {
    regions.iter().fold(0, |b, &r| b | region_bit(r))
}

impl Gen {
    fn set(&mut self, c: Column, t: usize, x: f32) {
        self.v[c.slot()][t] = x;
    }

    fn get(&self, c: Column, t: usize) -> f32 {
        self.v[c.slot()][t]
    }

    fn poisson(&mut self, mean: f64) -> usize {
        Poisson::new(mean).unwrap().sample(&mut self.rng) as usize
    }

    fn sites(&mut self) -> Vec<Site> {
        let mut sites: Vec<Site> = Vec::new();
        let wanted = [(Some(Attribute::FourWay), 1.0), (Some(Attribute::ThreeWay), 0.8), (None, 0.4)];
        for (kind, mean) in wanted {
            for _ in 0..self.poisson(mean) {
                // Up to five tries at a place that overlaps no other site.
                for _ in 0..5 {
                    let len = if kind.is_some() {
                        self.rng.gen_range(40..=120)
                    } else {
                        self.rng.gen_range(20..=40)
                    };
                    let start = self.rng.gen_range(0..STEPS - 10);
                    let end = (start + len).min(STEPS);
                    if sites.iter().all(|s| end <= s.start || start >= s.end) {
                        let crosswalk = kind.is_none() || self.rng.gen_bool(0.7);
                        sites.push(Site { kind, start, end, crosswalk });
                        break;
                    }
                }
            }
        }
        sites
    }

    /// Map attributes and presence columns of the sites.
    fn paint_sites(&mut self, sites: &[Site]) {
        for s in sites {
            for t in s.start..s.end {
                let phase = s.phase(t);
                let intersection = s.kind.is_some();
                self.in_intersection[t] = intersection;
                self.in_crosswalk[t] = s.crosswalk;
                self.kind[t] = s.kind;
                let mut regions = vec![Region::Full];
                regions.extend(FIXED.iter().zip(phase).filter(|(_, on)| *on).map(|(r, _)| *r));
                if intersection {
                    regions.push(Region::Intersection);
                }
                if s.crosswalk {
                    regions.push(Region::Crosswalk);
                }
                if let Some(kind) = s.kind {
                    let mut values = vec![0.0; Attribute::COUNT];
                    values[kind.index()] = 1.0;
                    let place = Place {
                        kind: PlaceKind::Intersection,
                        track_id: None,
                        regions: region_bits(&regions),
                        values,
                        x_m: 10.0,
                        y_m: 0.0,
                        map_x_m: 0.0,
                        map_y_m: 0.0,
                        length_m: 20.0,
                        width_m: 20.0,
                        yaw: 0.0,
                    };
                    self.places[t].push((usize::MAX, place));
                }
                for &r in &regions {
                    if let Some(kind) = s.kind {
                        self.set(Column::Score(kind, r), t, 1.0);
                        self.set(Column::Presence(Region::Intersection, r), t, 1.0);
                    }
                    if s.crosswalk {
                        self.set(Column::Presence(Region::Crosswalk, r), t, 1.0);
                    }
                }
            }
        }
    }

    /// One episode of a vehicle attribute at vehicle `id`: 1.0 at its place, which lies in
    /// `full` and the chosen regions (the map regions only where the map has them; inside
    /// an intersection it takes the intersection's kind). The columns follow from the
    /// places ([`Gen::pool_places`]).
    fn paint_episode(
        &mut self,
        id: usize,
        attr: Attribute,
        frames: std::ops::Range<usize>,
        regions: [bool; 5],
    ) {
        for t in frames {
            let mut rs = vec![Region::Full];
            rs.extend(FIXED.iter().zip(regions).filter(|(_, on)| *on).map(|(r, _)| *r));
            if regions[3] && self.in_intersection[t] {
                rs.push(Region::Intersection);
            }
            if regions[4] && self.in_crosswalk[t] {
                rs.push(Region::Crosswalk);
            }
            let kind = if regions[3] { self.kind[t] } else { None };
            let p = self.place(t, id, region_bits(&rs));
            p.values[attr.index()] = 1.0;
            if let Some(k) = kind {
                p.values[k.index()] = 1.0;
            }
        }
    }

    /// Vehicle `id`'s place at frame `t`, made with `regions` if it is not there yet.
    fn place(&mut self, t: usize, id: usize, regions: u8) -> &mut Place {
        let at = match self.places[t].iter().position(|(v, _)| *v == id) {
            Some(i) => i,
            None => {
                let place = Place {
                    kind: PlaceKind::Vehicle,
                    track_id: Some(format!("veh{id}")),
                    regions,
                    values: vec![0.0; Attribute::COUNT],
                    x_m: self.rng.gen_range(-40.0..40.0),
                    y_m: self.rng.gen_range(-10.0..10.0),
                    map_x_m: 0.0,
                    map_y_m: 0.0,
                    length_m: 4.5,
                    width_m: 1.8,
                    yaw: 0.0,
                };
                self.places[t].push((id, place));
                self.places[t].len() - 1
            }
        };
        &mut self.places[t][at].1
    }

    /// Background traffic: vehicles keeping their lane at a cruising speed, each in a
    /// fixed set of regions for the whole log.
    fn paint_background(&mut self) {
        for _ in 0..BACKGROUND_VEHICLES {
            let id = self.vehicles;
            self.vehicles += 1;
            let regions = self.regions([0.4, 0.4, 0.3]);
            let start = self.rng.gen_range(0..STEPS / 2);
            let end = self.rng.gen_range(start + 1..=STEPS);
            self.paint_episode(id, Attribute::KeepingLane, start..end, regions);
        }
    }

    /// Each vehicle's speed (0 where stopped or parked), and the vehicle tags' columns
    /// pooled from the places as `pool` pools them: the maximum over the vehicles in the
    /// region (map tags come from the sites, [`Gen::paint_sites`]).
    fn pool_places(&mut self) {
        let speeds: Vec<f32> = (0..self.vehicles).map(|_| self.rng.gen_range(3.0..16.0)).collect();
        for t in 0..STEPS {
            let mut places = std::mem::take(&mut self.places[t]);
            for (id, p) in &mut places {
                if p.kind == PlaceKind::Vehicle {
                    let still = p.value(Attribute::Stopped) > 0.0 || p.value(Attribute::Parked) > 0.0;
                    p.values[Attribute::Speed.index()] = if still { 0.0 } else { speeds[*id] };
                }
            }
            for (_, p) in &places {
                for &a in Attribute::ALL.iter().filter(|&&a| sdvsearch::places::is_spatial(a)) {
                    if p.kind != PlaceKind::Vehicle || sdvsearch::places::is_map_tag(a) {
                        continue;
                    }
                    for &r in Region::ALL {
                        if p.in_region(r) {
                            let c = Column::Score(a, r);
                            let v = self.get(c, t).max(p.value(a));
                            self.set(c, t, v);
                        }
                    }
                }
            }
            self.places[t] = places;
        }
    }

    fn regions(&mut self, probs: [f64; 3]) -> [bool; 5] {
        [
            self.rng.gen_bool(probs[0]),
            self.rng.gen_bool(probs[1]),
            self.rng.gen_bool(probs[2]),
            self.rng.gen_bool(0.6),
            self.rng.gen_bool(0.3),
        ]
    }

    /// Vehicle attributes, each episode a vehicle of its own, with the usual companions at
    /// the same vehicle: braking_for comes with braking, blocked_by and parked with stopped,
    /// and braking is often followed by stopping.
    fn paint_vehicles(&mut self) {
        for prof in &VEHICLE {
            for _ in 0..self.poisson(prof.mean) {
                let id = self.vehicles;
                self.vehicles += 1;
                let len = self.rng.gen_range(prof.frames.0..=prof.frames.1);
                let start = self.rng.gen_range(0..STEPS);
                let end = (start + len).min(STEPS);
                let regions = self.regions(prof.regions);
                self.paint_episode(id, prof.attr, start..end, regions);
                let mut braking = prof.attr == Attribute::Braking;
                match prof.attr {
                    Attribute::BrakingFor => {
                        self.paint_episode(id, Attribute::Braking, start..end, regions);
                        braking = true;
                    }
                    Attribute::BlockedBy | Attribute::Parked => {
                        self.paint_episode(id, Attribute::Stopped, start..end, regions)
                    }
                    _ => {}
                }
                if braking && self.rng.gen_bool(0.4) {
                    let s = (end + self.rng.gen_range(0..30)).min(STEPS);
                    let e = (s + self.rng.gen_range(10..=60)).min(STEPS);
                    self.paint_episode(id, Attribute::Stopped, s..e, regions);
                }
            }
        }
    }

    /// A random walk on multiples of `step` in `[lo, hi]`, moving one step with
    /// probability `p_move` per frame.
    fn walk(&mut self, step: f32, lo: f32, hi: f32, p_move: f64) -> Vec<f32> {
        let steps = ((hi - lo) / step) as i32;
        let mut k = self.rng.gen_range(0..=steps);
        (0..STEPS)
            .map(|_| {
                if self.rng.gen_bool(p_move) {
                    k = (k + if self.rng.gen_bool(0.5) { 1 } else { -1 }).clamp(0, steps);
                }
                lo + k as f32 * step
            })
            .collect()
    }

    /// Vehicle and pedestrian counts per region (full at least front + behind + the rest,
    /// and at least around), with a vehicle wherever a vehicle attribute is; speed as a
    /// smooth value where vehicles are.
    fn paint_densities(&mut self) {
        let vehicle_attrs: Vec<Attribute> = VEHICLE.iter().map(|p| p.attr).collect();
        let has_vehicle =
            |g: &Gen, r: Region, t: usize| vehicle_attrs.iter().any(|&a| g.get(Column::Score(a, r), t) > 0.0);
        for (attr, step, p_move, scale) in
            [(Attribute::VehicleDensity, 1.0, 0.04, 1.0), (Attribute::PedestrianDensity, 0.25, 0.1, 0.5)]
        {
            let front = self.walk(step, 0.0, 10.0 * scale, p_move);
            let behind = self.walk(step, 0.0, 8.0 * scale, p_move);
            let around = self.walk(step, 0.0, 4.0 * scale, p_move);
            let rest = self.walk(step, 0.0, 6.0 * scale, p_move);
            let map = self.walk(step, 0.0, 4.0 * scale, p_move);
            for t in 0..STEPS {
                let floor = |g: &Gen, r: Region| {
                    if attr == Attribute::VehicleDensity && has_vehicle(g, r, t) {
                        1.0
                    } else {
                        0.0
                    }
                };
                let f = front[t].max(floor(self, Region::Front));
                let b = behind[t].max(floor(self, Region::Behind));
                let a = around[t].max(floor(self, Region::Around));
                let i =
                    if self.in_intersection[t] { map[t].max(floor(self, Region::Intersection)) } else { 0.0 };
                let c = if self.in_crosswalk[t] {
                    let on_crosswalk =
                        if attr == Attribute::PedestrianDensity { map[t] + 0.5 } else { map[t] * 0.5 };
                    (on_crosswalk / step).round() * step
                } else {
                    0.0
                }
                .max(floor(self, Region::Crosswalk));
                let full = (f + b + rest[t]).max(a).max(i).max(c).max(floor(self, Region::Full));
                for (r, x) in [
                    (Region::Full, full),
                    (Region::Front, f),
                    (Region::Behind, b),
                    (Region::Around, a),
                    (Region::Intersection, i),
                    (Region::Crosswalk, c),
                ] {
                    self.set(Column::Score(attr, r), t, x);
                }
            }
        }
    }
}

/// The scores of log `i`, deterministic from [`SEED`].
fn generate(i: usize) -> ScoredLog {
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    rng.set_stream(i as u64);
    let mut g = Gen {
        rng,
        v: vec![vec![0.0; STEPS]; Column::COUNT],
        in_intersection: vec![false; STEPS],
        in_crosswalk: vec![false; STEPS],
        kind: vec![None; STEPS],
        places: vec![Vec::new(); STEPS],
        vehicles: 0,
    };
    let sites = g.sites();
    g.paint_sites(&sites);
    g.paint_vehicles();
    g.paint_background();
    g.pool_places();
    g.paint_densities();

    let start_ns = 1_700_000_000_000_000_000 + i as u64 * 3_600_000_000_000;
    let frames = (0..STEPS)
        .map(|t| FrameScores {
            time: start_ns + t as u64 * FRAME_NS,
            values: g.v.iter().map(|col| col[t]).collect(),
            places: g.places[t].iter().map(|(_, p)| p.clone()).collect(),
            sdv: Default::default(),
        })
        .collect();
    let key = format!("/bench/log-{i:06}.mcap");
    let meta = IndexedLog {
        key: key.clone(),
        path: PathBuf::from(&key),
        log_id: format!("log-{i:06}"),
        network: format!("synthetic-{}", i % 10),
        split: ["train", "train", "train", "val", "test"][i % 5].to_string(),
        file_size: 40_000_000 + g.rng.gen_range(0..20_000_000),
        mtime_ns: start_ns + 60_000_000_000,
        start_ns,
        n_steps: STEPS as u64,
        frame_ms: FRAME_NS / 1_000_000,
        duration_ms: STEPS as u64 * FRAME_NS / 1_000_000,
        tagger: "track".to_string(),
        model: None,
        has_map: true,
        tracks: Vec::new(),
        content_id: String::new(),
    };
    ScoredLog { meta, frames }
}

/// What brute force keeps of one log: `cols[k][frame]` for `columns[k]`, and each frame's
/// places with the values of `attributes`.
struct Kept {
    cols: Vec<Vec<f32>>,
    places: Vec<PlaceRows>,
}

fn keep(log: &ScoredLog, columns: &[Column], attributes: &[Attribute]) -> Kept {
    Kept {
        cols: columns.iter().map(|c| log.frames.iter().map(|f| f.get(*c)).collect()).collect(),
        places: log
            .frames
            .iter()
            .map(|f| {
                let mut rows = PlaceRows::default();
                for p in &f.places {
                    rows.push(p, attributes);
                }
                rows
            })
            .collect(),
    }
}

/// Kept places as a [`PlaceSource`]: the attributes asked for, picked out of the kept ones.
struct KeptPlaces<'a> {
    frames: &'a [PlaceRows],
    kept: &'a [Attribute],
}

impl PlaceSource for KeptPlaces<'_> {
    fn places(&self, i: usize, attributes: &[Attribute], out: &mut PlaceRows) {
        out.clear();
        let rows = &self.frames[i];
        let picks: Vec<usize> =
            attributes.iter().map(|a| self.kept.iter().position(|k| k == a).expect("kept")).collect();
        out.kinds.extend_from_slice(&rows.kinds);
        out.regions.extend_from_slice(&rows.regions);
        let width = self.kept.len();
        for p in 0..rows.len() {
            out.values.extend(picks.iter().map(|&k| rows.values[p * width + k]));
        }
    }
}

/// The series of a plan, from the kept columns of every log.
fn series_for(plan: &Plan, union: &[Column], kept: &[Kept]) -> Vec<LogSeries> {
    let times_ms: Vec<u64> = (0..STEPS as u64).map(|t| t * FRAME_NS / 1_000_000).collect();
    kept.iter()
        .map(|k| {
            LogSeries::whole(
                times_ms.clone(),
                FRAME_NS / 1_000_000,
                plan.columns
                    .iter()
                    .map(|c| k.cols[union.iter().position(|u| u == c).expect("in the union")].clone())
                    .collect(),
            )
        })
        .collect()
}

/// Every log evaluated, every frame's places read (no bound, no candidate filter), hits
/// ranked like the index ranks them.
fn brute_force(
    plan: &Plan,
    logs: &[LogSeries],
    kept: &[Kept],
    attributes: &[Attribute],
    opts: SpanOptions,
) -> Vec<(usize, HitSpan)> {
    let mut hits = Vec::new();
    for (i, s) in logs.iter().enumerate() {
        let places = KeptPlaces { frames: &kept[i].places, kept: attributes };
        let scores = score_frames_brute_force(plan, s, &places, opts.min_score);
        hits.extend(spans(&scores, s, opts).into_iter().map(|span| (i, span)));
    }
    hits.sort_by(|(la, a), (lb, b)| {
        b.score
            .total_cmp(&a.score)
            .then((b.end_ms - b.start_ms).cmp(&(a.end_ms - a.start_ms)))
            .then(la.cmp(lb))
            .then(a.start_ms.cmp(&b.start_ms))
    });
    hits
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

fn p50_p99(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (percentile(&v, 0.50), percentile(&v, 0.99))
}

fn log_number(key: &str) -> usize {
    key.trim_start_matches("/bench/log-").trim_end_matches(".mcap").parse().expect("a bench log key")
}

fn main() {
    // `cargo bench` passes `--bench`; there are no other options.
    let plans: Vec<Plan> =
        QUERIES.iter().map(|(_, q)| Plan::compile(&sdvsearch::query::parse(q).unwrap())).collect();
    let mut union: Vec<Column> = Vec::new();
    for c in plans.iter().flat_map(|p| p.columns.iter()) {
        if !union.contains(c) {
            union.push(*c);
        }
    }
    let mut place_union: Vec<Attribute> = Vec::new();
    for a in plans.iter().flat_map(|p| p.place_attributes.iter()) {
        if !place_union.contains(a) {
            place_union.push(*a);
        }
    }

    let temp;
    let dir: PathBuf = match std::env::var_os(DIR_ENV) {
        Some(d) => PathBuf::from(d),
        None => {
            temp = tempfile::tempdir().unwrap();
            temp.path().join("index")
        }
    };
    std::fs::create_dir_all(&dir).unwrap();
    let reuse = sdvsearch::index::Manifest::read(&dir).unwrap().is_some();
    println!(
        "synthetic index: {LOGS} logs x {STEPS} timesteps = {} timesteps ({} s per log at 10 Hz), {} columns, seed {SEED:#x}, at {}",
        LOGS * STEPS,
        STEPS as u64 * FRAME_NS / 1_000_000_000,
        Column::COUNT,
        dir.display()
    );

    // 1. Build.
    let mut gen_s = 0.0;
    let mut kept: Vec<Kept> = Vec::with_capacity(LOGS);
    if reuse {
        println!(
            "{DIR_ENV}: an index is already there; reusing it (build not timed), regenerating the scores"
        );
        for i in 0..LOGS {
            let t = Instant::now();
            kept.push(keep(&generate(i), &union, &place_union));
            gen_s += t.elapsed().as_secs_f64();
        }
        println!("generating the scores: {gen_s:.2} s");
    } else {
        let logs = (0..LOGS).map(|i| {
            let t = Instant::now();
            let log = generate(i);
            kept.push(keep(&log, &union, &place_union));
            gen_s += t.elapsed().as_secs_f64();
            log
        });
        let t = Instant::now();
        let steps = write_scored(&dir, "track", Attribute::ALL, logs, COMMIT_EVERY, None).unwrap();
        let wall = t.elapsed().as_secs_f64();
        let write = wall - gen_s;
        assert_eq!(steps, (LOGS * STEPS) as u64);
        println!(
            "build: write_scored {steps} timesteps in {wall:.2} s wall, of which generating the scores {gen_s:.2} s; storage alone {write:.2} s = {:.0} timesteps/s ({:.0} logs/s), commit every {COMMIT_EVERY} logs",
            steps as f64 / write,
            LOGS as f64 / write
        );
    }
    let st = index_stats(&dir).unwrap();
    println!(
        "index: {} logs, {} timesteps, {:.2} h, {} segments; disk {:.1} MB = {:.2} bytes/timestep; score columns {:.1} MB = {:.2} bytes/timestep; places {:.1} MB = {:.2} bytes/timestep ({:.1} places per timestep, {:.2} bytes per place; other fast fields {:.1} MB, terms+postings {:.1} MB, store {:.1} MB)",
        st.logs,
        st.timesteps,
        st.hours,
        st.segments,
        st.disk_bytes as f64 / 1e6,
        st.disk_bytes_per_timestep,
        st.score_bytes as f64 / 1e6,
        st.score_bytes_per_timestep,
        st.place_bytes as f64 / 1e6,
        st.place_bytes_per_timestep,
        st.places_per_timestep,
        st.place_bytes as f64 / st.places.max(1) as f64,
        st.other_fast_bytes as f64 / 1e6,
        st.terms_bytes as f64 / 1e6,
        st.store_bytes as f64 / 1e6
    );
    println!("generated data (share of timesteps above 0 / of logs with some):");
    for (k, c) in union.iter().enumerate() {
        let frames = kept.iter().flat_map(|kp| kp.cols[k].iter()).filter(|&&x| x > 0.0).count();
        let logs = kept.iter().filter(|kp| kp.cols[k].iter().any(|&x| x > 0.0)).count();
        println!(
            "  {:<24} {:5.1} % of timesteps, {:5.1} % of logs",
            sdvsearch::query::plan::column_name(*c),
            100.0 * frames as f64 / (LOGS * STEPS) as f64,
            100.0 * logs as f64 / LOGS as f64
        );
    }

    // 2 and 3. Queries: the index and brute force, interleaved.
    let places_per_frame = kept.iter().flat_map(|k| k.places.iter()).map(PlaceRows::len).sum::<usize>()
        as f64
        / (LOGS * STEPS) as f64;
    println!("places: {places_per_frame:.1} per timestep");
    let series: Vec<Vec<LogSeries>> = plans.iter().map(|p| series_for(p, &union, &kept)).collect();
    let searcher = Searcher::open(&dir).unwrap();
    let opts = SearchOptions::default();
    let mut index_ms = vec![Vec::with_capacity(REPS); plans.len()];
    let mut brute_ms = vec![Vec::with_capacity(REPS); plans.len()];
    let t_all = Instant::now();
    for rep in 0..WARMUP + REPS {
        for (q, plan) in plans.iter().enumerate() {
            // Alternate which of the two goes first.
            for which in [rep % 2, 1 - rep % 2] {
                let t = Instant::now();
                if which == 0 {
                    black_box(searcher.search(plan, &opts).unwrap());
                } else {
                    black_box(brute_force(plan, &series[q], &kept, &place_union, opts.spans));
                }
                let ms = t.elapsed().as_secs_f64() * 1e3;
                if rep >= WARMUP {
                    if which == 0 { &mut index_ms[q] } else { &mut brute_ms[q] }.push(ms);
                }
            }
        }
    }
    println!(
        "timing: {WARMUP} warm-up + {REPS} timed repetitions per query, queries round-robin, index and brute force alternating, {:.1} s",
        t_all.elapsed().as_secs_f64()
    );

    let mut summary = Vec::new();
    for (q, plan) in plans.iter().enumerate() {
        let (name, text) = QUERIES[q];
        let result = searcher.search(plan, &opts).unwrap();
        let brute = brute_force(plan, &series[q], &kept, &place_union, opts.spans);
        // The same hits? Index hits name logs by reference; map them to log numbers.
        let mut keys = std::collections::HashMap::new();
        let mut from_index: Vec<(usize, usize, usize, u64, u64, f32)> = result
            .hits
            .iter()
            .map(|h| {
                let n = *keys.entry(h.log).or_insert_with(|| log_number(&searcher.log(h.log).unwrap().key));
                (n, h.span.first, h.span.end, h.span.start_ms, h.span.end_ms, h.span.score)
            })
            .collect();
        let mut from_brute: Vec<(usize, usize, usize, u64, u64, f32)> =
            brute.iter().map(|(n, s)| (*n, s.first, s.end, s.start_ms, s.end_ms, s.score)).collect();
        let by_place = |a: &(usize, usize, usize, u64, u64, f32),
                        b: &(usize, usize, usize, u64, u64, f32)| {
            (a.0, a.1, a.2).cmp(&(b.0, b.1, b.2))
        };
        from_index.sort_by(by_place);
        from_brute.sort_by(by_place);
        let same = from_index.len() == from_brute.len()
            && from_index
                .iter()
                .zip(&from_brute)
                .all(|(a, b)| by_place(a, b).is_eq() && (a.5 - b.5).abs() < 1e-5);
        let hit_logs = keys.len();
        let (ip50, ip99) = p50_p99(index_ms[q].clone());
        let (bp50, bp99) = p50_p99(brute_ms[q].clone());
        println!("\n{name}: {text}");
        println!("  plan: {}; support: {}", plan.query, result.support);
        println!(
            "  index: p50 {ip50:.3} ms, p99 {ip99:.3} ms; {} hits in {hit_logs} logs; {} of {} logs evaluated ({} timesteps)",
            result.hits.len(),
            result.logs_evaluated,
            result.logs_in_index,
            result.frames_evaluated
        );
        println!(
            "  brute force: p50 {bp50:.3} ms, p99 {bp99:.3} ms; {} hits; {LOGS} logs evaluated ({} timesteps)",
            brute.len(),
            LOGS * STEPS
        );
        println!("  ratio brute-force p50 / index p50: {:.2}x", bp50 / ip50);
        if same {
            println!(
                "  hits: the index and brute force agree ({} spans, same logs, frames and scores)",
                brute.len()
            );
        } else {
            println!(
                "  WARNING: hits differ: index {} spans, brute force {} spans",
                from_index.len(),
                from_brute.len()
            );
        }
        summary.push(format!(
            "{name} ({text}): index p50 {ip50:.3} ms p99 {ip99:.3} ms; brute force p50 {bp50:.3} ms p99 {bp99:.3} ms; ratio {:.2}x; {} hits, {}/{} logs evaluated{}",
            bp50 / ip50,
            result.hits.len(),
            result.logs_evaluated,
            result.logs_in_index,
            if same { "" } else { " (HITS DIFFER from brute force)" }
        ));
    }
    println!("\nsummary ({} timesteps, {} segments):", st.timesteps, st.segments);
    for line in summary {
        println!("  {line}");
    }
}
