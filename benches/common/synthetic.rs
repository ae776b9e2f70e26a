//! The synthetic fleet of the index benches (`search`, `splits`, `duckdb`): pooled scores of
//! generated logs, deterministic from [`SEED`]: episodes of each discrete attribute (a
//! Poisson number per log, 1-6 s, in a consistent set of regions), intersections as long
//! episodes, densities as slowly varying counts, speed as a smooth value. Also the
//! helpers those benches share (each uses some of them).

#![allow(dead_code)]

use std::path::PathBuf;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Poisson};
use sdvsearch::index::{IndexedLog, ScoredLog};
use sdvsearch::labels::{Attribute, Region};
use sdvsearch::places::{region_bit, Place, PlaceKind};
use sdvsearch::pool::{Column, FrameScores};

/// Timesteps per log (25 s at 10 Hz).
pub const STEPS: usize = 250;
pub const FRAME_NS: u64 = 100_000_000;
pub const SEED: u64 = 0x5d5e_a2c4_2020;

/// The benches' queries: (name, query).
pub const QUERIES: [(&str, &str); 7] = [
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
pub fn generate(i: usize) -> ScoredLog {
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

/// Where an index bench keeps its data: `SDVSEARCH_BENCH_DIR/NAME` (kept and reused by the
/// next run) when that is set, else a temporary directory (the guard removes it).
pub fn bench_root(name: &str) -> (Option<tempfile::TempDir>, PathBuf) {
    match std::env::var_os("SDVSEARCH_BENCH_DIR") {
        Some(d) => (None, PathBuf::from(d).join(name)),
        None => {
            let temp = tempfile::tempdir().unwrap();
            let root = temp.path().to_path_buf();
            (Some(temp), root)
        }
    }
}

/// The `q` quantile of some timings (nearest rank).
pub fn percentile(mut v: Vec<f64>, q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// A count from the environment variable `var`, else `default`.
pub fn env_count(var: &str, default: usize) -> usize {
    std::env::var(var).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}
