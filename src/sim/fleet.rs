//! A simulated fleet: many logs over several road networks, split by network.
//!
//! For every log: one SUMO run on its network with its own seed ([`super::sumo`]), the FCD
//! trajectories around the SDV ([`super::fcd`]), LiDAR ray-cast from the SDV's roof at every
//! 10 Hz step ([`super::lidar`]), ground-truth tags ([`crate::labels`]), all streamed into an
//! MCAP log ([`crate::log::write`]). Logs run in parallel, each on one thread.
//!
//! Networks and splits: a generated kind (`grid`, `spider`, `random`) becomes several
//! distinct networks (variants `v0`, `v1`, ...); variant `v` is in split
//! `train` for `v % 5 < 3`, `val` for 3 and `test` for 4, so the test logs come from
//! networks the model never saw. A given network file or a named real network is one
//! network, whose split is given by the caller (default `test`: a real map held out).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Context, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::lidar::{Caster, Obstacle, SensorModel, StaticScene};
use super::net;
use super::sumo::{self, NetworkSpec, PreparedNetwork, SumoTools, TrafficConfig, TrafficRun};
use crate::geom::Pose3;
use crate::labels::{label_log, LabelConfig};
use crate::log::write::{LogWriter, WriteOptions};
use crate::log::{ActorFrame, EgoPose, HdMap, LogMeta, Nanos};

/// Log time of the first log; later logs start 1000 s apart so times never collide.
const EPOCH_NS: Nanos = 1_767_225_600_000_000_000; // 2026-01-01T00:00:00Z

#[derive(Clone, Debug)]
pub struct FleetConfig {
    /// `grid`, `spider`, `random`, a named real network (`berlin`) or a network file.
    pub network: String,
    pub logs: usize,
    pub out: PathBuf,
    /// Length of each log in seconds.
    pub seconds: f64,
    pub seed: u64,
    /// Parallel logs (each on one thread; SUMO runs as a child process).
    pub jobs: usize,
    pub sensor: SensorModel,
    /// Split of a single (file or real) network.
    pub single_network_split: String,
    /// Number of distinct networks for a generated kind; `None`: one per 4 logs, at least 5.
    pub networks: Option<usize>,
    pub write: WriteOptions,
    /// Seconds of traffic before the log window, so the network is full.
    pub warmup_s: f64,
    /// Logs recorded from one SUMO run (one SDV each).
    pub sdvs_per_run: usize,
    /// Moving vehicles per km of vehicle lane when recording starts
    /// ([`TrafficConfig::vehicle_density_per_km`]).
    pub vehicle_density_per_km: f64,
    /// Share of kerb-side parking slots holding a parked vehicle
    /// ([`TrafficConfig::parked_fraction`]).
    pub parked_fraction: f64,
    /// The splits whose logs are simulated; the others' are planned (so the logs kept are
    /// the same ones a full run writes) but not simulated.
    pub only_splits: Vec<String>,
}

impl FleetConfig {
    pub fn new(network: &str, logs: usize, out: &Path) -> FleetConfig {
        FleetConfig {
            network: network.to_string(),
            logs,
            out: out.to_path_buf(),
            seconds: 25.0,
            seed: 1,
            jobs: std::thread::available_parallelism().map_or(1, |n| n.get()),
            sensor: SensorModel::vlp32c(),
            single_network_split: "test".to_string(),
            networks: None,
            write: WriteOptions::default(),
            warmup_s: 60.0,
            sdvs_per_run: 8,
            vehicle_density_per_km: TrafficConfig::default().vehicle_density_per_km,
            parked_fraction: TrafficConfig::default().parked_fraction,
            only_splits: SPLITS.iter().map(|s| s.to_string()).collect(),
        }
    }
}

/// The splits of a fleet.
pub const SPLITS: [&str; 3] = ["train", "val", "test"];

/// The split of generated network variant `v`.
pub fn split_of_variant(v: usize) -> &'static str {
    match v % 5 {
        0..=2 => "train",
        3 => "val",
        _ => "test",
    }
}

/// One log's plan, fixed before anything runs so that results do not depend on scheduling.
#[derive(Clone, Debug)]
pub struct LogPlan {
    pub index: usize,
    pub log_id: String,
    pub network: usize,
    pub split: String,
    pub seed: u64,
    pub path: PathBuf,
}

/// What became of one log.
#[derive(Debug)]
pub struct LogOutcome {
    pub plan: LogPlan,
    pub result: Result<LogFigures>,
}

#[derive(Clone, Debug, Default)]
pub struct LogFigures {
    pub bytes: u64,
    pub frames: usize,
    pub points: u64,
    pub sumo_s: f64,
    /// Seconds spent ray casting, and encoding + compressing + writing the log.
    pub cast_s: f64,
    pub write_s: f64,
    /// Seconds spent computing ground-truth tags.
    pub label_s: f64,
    pub total_s: f64,
}

/// A mixing function (SplitMix64) to derive independent seeds from the fleet seed.
pub fn derive_seed(seed: u64, index: u64) -> u64 {
    let mut z = seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(0x632B_E59B_D9B3_E5D5);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Prepared networks and their maps, shared by the logs on them.
pub struct NetworkSet {
    pub networks: Vec<(PreparedNetwork, HdMap, String)>,
}

pub fn plan_networks(cfg: &FleetConfig) -> Result<(NetworkSpec, usize)> {
    let spec: NetworkSpec = cfg.network.parse()?;
    let count = if is_generated(&spec) { cfg.networks.unwrap_or((cfg.logs / 4).max(5)) } else { 1 };
    Ok((spec, count))
}

fn is_generated(spec: &NetworkSpec) -> bool {
    matches!(spec, NetworkSpec::Grid | NetworkSpec::Spider | NetworkSpec::Random)
}

pub fn prepare_networks(tools: &SumoTools, cfg: &FleetConfig, work: &Path) -> Result<NetworkSet> {
    let (spec, count) = plan_networks(cfg)?;
    let networks = (0..count)
        .into_par_iter()
        .map(|v| {
            let dir = work.join(format!("network-{v}"));
            std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot create", dir.display()))?;
            let prepared =
                sumo::prepare_network(tools, &spec, v as u32, derive_seed(cfg.seed, 1000 + v as u64), &dir)?;
            let (map, _) = net::load_network(&prepared.net_file, prepared.poly_file.as_deref())
                .with_context(|| format!("network {}", prepared.name))?;
            Ok((prepared, map, network_split(cfg, &spec, v)))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(NetworkSet { networks })
}

/// The split of network `v` of the fleet: by variant for a generated kind, the caller's
/// for a single network.
fn network_split(cfg: &FleetConfig, spec: &NetworkSpec, v: usize) -> String {
    if is_generated(spec) {
        split_of_variant(v).to_string()
    } else {
        cfg.single_network_split.clone()
    }
}

/// The split of each log of the fleet, in plan order ([`plan_logs`]), without preparing a
/// network.
pub fn log_splits(cfg: &FleetConfig) -> Result<Vec<String>> {
    let (spec, count) = plan_networks(cfg)?;
    Ok((0..cfg.logs).map(|i| network_split(cfg, &spec, i % count)).collect())
}

pub fn plan_logs(cfg: &FleetConfig, set: &NetworkSet) -> Vec<LogPlan> {
    (0..cfg.logs)
        .map(|i| {
            let network = i % set.networks.len();
            let (prepared, _, split) = &set.networks[network];
            let log_id = format!("{}-s{}-{:04}", prepared.name, cfg.seed, i);
            let path = cfg.out.join(split).join(format!("{log_id}.mcap"));
            LogPlan {
                index: i,
                log_id,
                network,
                split: split.clone(),
                seed: derive_seed(cfg.seed, i as u64),
                path,
            }
        })
        .collect()
}

/// Groups the logs into SUMO runs: logs on the same network, in plan order, at most
/// `sdvs_per_run` to a run. Fixed by the plan alone, so results do not depend on scheduling.
pub fn plan_batches(cfg: &FleetConfig, plans: &[LogPlan]) -> Vec<Vec<LogPlan>> {
    let mut by_network: std::collections::BTreeMap<usize, Vec<LogPlan>> = Default::default();
    for p in plans {
        by_network.entry(p.network).or_default().push(p.clone());
    }
    let mut batches: Vec<Vec<LogPlan>> = by_network
        .into_values()
        .flat_map(|v| v.chunks(cfg.sdvs_per_run.max(1)).map(<[_]>::to_vec).collect::<Vec<_>>())
        .collect();
    batches.sort_by_key(|b| b[0].index);
    batches
}

/// Simulates the whole fleet. `on_done` is called after each log (for a progress bar).
pub fn simulate_fleet(cfg: &FleetConfig, on_done: &(dyn Fn(&LogOutcome) + Sync)) -> Result<Vec<LogOutcome>> {
    let tools = SumoTools::locate()?;
    let work = cfg.out.join(".work");
    std::fs::create_dir_all(&work).with_context(|| format!("{}: cannot create", work.display()))?;
    let set = prepare_networks(&tools, cfg, &work)?;
    let mut plans = plan_logs(cfg, &set);
    // Each kept log has the index, seed and SUMO run (batches are per network, and a
    // network is in one split) that it has in a run of every split.
    plans.retain(|p| cfg.only_splits.contains(&p.split));
    for split in SPLITS {
        std::fs::create_dir_all(cfg.out.join(split))?;
    }
    let batches = plan_batches(cfg, &plans);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(cfg.jobs.max(1)).build()?;
    let done = AtomicUsize::new(0);
    let mut outcomes: Vec<LogOutcome> = pool.install(|| {
        batches
            .par_iter()
            .flat_map_iter(|batch| {
                let (prepared, map, _) = &set.networks[batch[0].network];
                let dir = work.join(format!("run-{}", batch[0].log_id));
                let results = simulate_batch(&tools, cfg, batch, prepared, map, &dir, &|plan, result| {
                    done.fetch_add(1, Ordering::Relaxed);
                    on_done(&LogOutcome {
                        plan: plan.clone(),
                        result: result.cloned().map_err(|e| anyhow::anyhow!("{e:#}")),
                    });
                });
                let _ = std::fs::remove_dir_all(&dir);
                batch
                    .iter()
                    .cloned()
                    .zip(results)
                    .map(|(plan, result)| LogOutcome { plan, result })
                    .collect::<Vec<_>>()
            })
            .collect()
    });
    outcomes.sort_by_key(|o| o.plan.index);
    Ok(outcomes)
}

/// Simulates one log into `plan.path` (a batch of one).
pub fn simulate_log(
    tools: &SumoTools,
    cfg: &FleetConfig,
    plan: &LogPlan,
    prepared: &PreparedNetwork,
    map: &HdMap,
    work: &Path,
) -> Result<LogFigures> {
    let mut results = simulate_batch(tools, cfg, std::slice::from_ref(plan), prepared, map, work, &|_, _| {});
    results.remove(0)
}

/// Simulates the logs of one batch from a single SUMO run with one SDV per log. `on_done`
/// sees each log as soon as it is written.
pub fn simulate_batch(
    tools: &SumoTools,
    cfg: &FleetConfig,
    batch: &[LogPlan],
    prepared: &PreparedNetwork,
    map: &HdMap,
    work: &Path,
    on_done: &(dyn Fn(&LogPlan, Result<&LogFigures, &anyhow::Error>) + Sync),
) -> Vec<Result<LogFigures>> {
    let mut results: Vec<Option<Result<LogFigures>>> = (0..batch.len()).map(|_| None).collect();
    // Logs whose SDV did not stay in the simulation get another run (new seed), twice at most.
    for attempt in 0..3u64 {
        let pending: Vec<usize> =
            (0..batch.len()).filter(|&i| results[i].as_ref().is_none_or(|r| r.is_err())).collect();
        if pending.is_empty() {
            break;
        }
        let started = std::time::Instant::now();
        let run = (|| -> Result<TrafficRun> {
            std::fs::create_dir_all(work).with_context(|| format!("{}: cannot create", work.display()))?;
            // Spare SDVs: one that leaves the network early does not cost its log.
            let wanted = pending.len() + pending.len().div_ceil(2);
            let traffic = TrafficConfig {
                seed: if attempt == 0 { batch[0].seed } else { derive_seed(batch[0].seed, 7919 * attempt) },
                warmup_s: cfg.warmup_s,
                record_s: cfg.seconds,
                sdv_count: wanted.min(32),
                vehicle_density_per_km: cfg.vehicle_density_per_km,
                parked_fraction: cfg.parked_fraction,
                ..TrafficConfig::default()
            };
            Ok(sumo::run_traffic(tools, prepared, &traffic, work)?)
        })();
        let sumo_s = started.elapsed().as_secs_f64() / pending.len() as f64;
        let run = match run {
            Ok(run) => run,
            Err(e) => {
                let msg = format!("{e:#}");
                for &i in &pending {
                    results[i] = Some(Err(anyhow::anyhow!("log {}: {msg}", batch[i].log_id)));
                }
                continue;
            }
        };
        let written: Vec<(usize, Result<LogFigures>)> = pending
            .par_iter()
            .enumerate()
            .filter_map(|(k, &i)| {
                let (sdv_id, _) = run.sdvs.get(k)?;
                let plan = &batch[i];
                let t = std::time::Instant::now();
                let result = write_sdv_log(tools, cfg, plan, prepared, map, &run, sdv_id, k).map(|mut f| {
                    f.sumo_s = sumo_s;
                    f.total_s = sumo_s + t.elapsed().as_secs_f64();
                    f
                });
                // A written log is final: report it now (progress moves log by log); a
                // failed one may be retried by the next run and is reported at the end.
                if let Ok(f) = &result {
                    on_done(plan, Ok(f));
                }
                Some((i, result))
            })
            .collect();
        for &i in &pending {
            results[i] = Some(Err(anyhow::anyhow!(
                "log {}: no SDV stayed in the simulation for the whole log in 3 SUMO runs",
                batch[i].log_id
            )));
        }
        for (i, r) in written {
            results[i] = Some(r);
        }
    }
    batch
        .iter()
        .zip(results)
        .map(|(plan, r)| {
            let r = r.unwrap_or_else(|| Err(anyhow::anyhow!("log {}: not simulated", plan.log_id)));
            if let Err(e) = &r {
                on_done(plan, Err(e));
            }
            r
        })
        .collect()
}

/// Writes the log of one SDV of a run.
#[allow(clippy::too_many_arguments)]
fn write_sdv_log(
    tools: &SumoTools,
    cfg: &FleetConfig,
    plan: &LogPlan,
    prepared: &PreparedNetwork,
    map: &HdMap,
    run: &TrafficRun,
    sdv_id: &str,
    sdv_index: usize,
) -> Result<LogFigures> {
    let frames = run.frames_of(sdv_id)?;
    // The log starts at its own time so logs never overlap; a frame holds what is within
    // the recording radius of this SDV (the run records around all of its SDVs).
    let start_ns = EPOCH_NS + plan.index as u64 * 1_000_000_000_000;
    let radius = TrafficConfig::default().fcd_radius_m;
    let actor_frames: Vec<ActorFrame> = frames
        .iter()
        .filter_map(|f| {
            let sdv = f.actors.iter().find(|a| a.is_sdv)?;
            let (sx, sy) = (sdv.x, sdv.y);
            Some(ActorFrame {
                time: start_ns + ((f.time_s - run.begin_s) * 1e9).round().max(0.0) as u64,
                actors: f.actors.iter().filter(|a| (a.x - sx).hypot(a.y - sy) <= radius).cloned().collect(),
            })
        })
        .collect();
    anyhow::ensure!(
        actor_frames.len() >= 10,
        "log {}: the SDV is in only {} frames of the window",
        plan.log_id,
        actor_frames.len()
    );
    let t_label = std::time::Instant::now();
    let tags = label_log(&actor_frames, map, &LabelConfig::default());
    let label_s = t_label.elapsed().as_secs_f64();

    let duration = actor_frames.last().map_or(0, |f| f.time - actor_frames[0].time);
    let meta = LogMeta {
        log_id: plan.log_id.clone(),
        simulator: "sumo".to_string(),
        simulator_version: tools.version_number().to_string(),
        network: prepared.name.clone(),
        seed: plan.seed,
        split: plan.split.clone(),
        start_time: actor_frames[0].time,
        duration,
    };
    let sdv_height = actor_frames[0].actors.iter().find(|a| a.is_sdv).map_or(1.5, |a| a.size[2]);
    // Roof mount: 0.3 m forward of the box centre, 0.3 m above the roof.
    let ego_from_lidar = Pose3::from_xyz_yaw(0.3, 0.0, sdv_height + 0.3, 0.0);
    let mut writer = LogWriter::create(&plan.path, &meta, Some(map), ego_from_lidar, &cfg.write)?;
    let scene = StaticScene::new(map);
    let mut caster = Caster::new(cfg.sensor.clone());
    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(plan.seed ^ 0x11DA_5EED, sdv_index as u64));
    let mut points = 0u64;
    let (mut cast_s, mut write_s) = (0.0, 0.0);
    for (frame, tag) in actor_frames.iter().zip(&tags) {
        let sdv = frame.actors.iter().find(|a| a.is_sdv).expect("frames were filtered on the SDV");
        let map_from_ego = Pose3::from_xyz_yaw(sdv.x, sdv.y, sdv.z - sdv.size[2] / 2.0, sdv.yaw);
        writer.write_pose(&EgoPose { time: frame.time, map_from_ego })?;
        let obstacles: Vec<Obstacle> =
            frame.actors.iter().filter(|a| !a.is_sdv).map(Obstacle::from_actor).collect();
        let map_from_lidar = map_from_ego.compose(&ego_from_lidar);
        let t = std::time::Instant::now();
        let mut sweep = caster.cast(map_from_lidar, &obstacles, &scene, 0.0, &mut rng).into_sweep(frame.time);
        quantize_like_a_sensor(&mut sweep);
        cast_s += t.elapsed().as_secs_f64();
        points += sweep.points.len() as u64;
        let t = std::time::Instant::now();
        writer.write_sweep(&sweep)?;
        writer.write_actors(frame)?;
        writer.write_tags(tag)?;
        write_s += t.elapsed().as_secs_f64();
    }
    let t = std::time::Instant::now();
    let bytes = writer.finish()?;
    write_s += t.elapsed().as_secs_f64();
    Ok(LogFigures {
        bytes,
        frames: actor_frames.len(),
        points,
        sumo_s: 0.0,
        cast_s,
        write_s,
        label_s,
        total_s: 0.0,
    })
}

/// Coordinate resolution of written points: 2^-9 m (about 2 mm), finer than real sensors'
/// range resolution (2-4 mm) and far below their noise (2-3 cm).
pub const POINT_RESOLUTION_M: f32 = 1.0 / 512.0;

/// Rounds coordinates to [`POINT_RESOLUTION_M`] and intensities to 8 bits (k/256), as a real
/// sensor's fixed-point output would be. Values that are multiples of a power of two leave
/// the low mantissa bits zero, which roughly halves what zstd has to store per point.
pub fn quantize_like_a_sensor(sweep: &mut crate::log::Sweep) {
    let scale = 1.0 / POINT_RESOLUTION_M;
    for p in &mut sweep.points {
        for v in p.iter_mut() {
            *v = (*v * scale).round() / scale;
        }
    }
    if let Some(intensity) = &mut sweep.intensity {
        for v in intensity.iter_mut() {
            *v = (*v * 256.0).floor().min(255.0) / 256.0;
        }
    }
}
