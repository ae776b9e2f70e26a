//! `sdvsearch sim`: simulate a fleet of logs.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use super::{one_line, Outcome};
use crate::log::write::Compression;
use crate::sim::fleet::{log_splits, simulate_fleet, FleetConfig, SPLITS};
use crate::sim::lidar::SensorModel;

#[derive(Args, Debug)]
pub struct SimArgs {
    /// Road network: `grid`, `spider`, `random`, `berlin` (a real OSM-derived network shipped
    /// with SUMO) or a path to a SUMO `.net.xml[.gz]` or an OSM `.osm` file.
    #[arg(long, default_value = "grid")]
    network: String,
    /// Number of logs.
    #[arg(long, default_value_t = 20)]
    logs: usize,
    /// Output directory; logs go to OUT/{train,val,test}/.
    #[arg(long, default_value = "out/fleet")]
    out: PathBuf,
    /// Length of each log in seconds.
    #[arg(long, default_value_t = 25.0)]
    seconds: f64,
    /// Fleet seed: the same seed gives the same logs.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Logs simulated in parallel (default: one per core).
    #[arg(long)]
    jobs: Option<usize>,
    /// LiDAR model: `vlp32c` (default), `hdl64e`, or `test` (16 beams, for quick runs).
    #[arg(long, default_value = "vlp32c")]
    sensor: String,
    /// Number of distinct networks for a generated kind (default: one per 4 logs, at least 5).
    #[arg(long)]
    networks: Option<usize>,
    /// Split for a single given network (a file or a real network).
    #[arg(long, default_value = "test")]
    split: String,
    /// Simulate only the logs of these splits (comma-separated; default all three). The
    /// logs kept are those a run of every split writes: `--only-splits train,val` leaves
    /// out the test networks' logs of a training fleet.
    #[arg(long, value_delimiter = ',', value_name = "SPLIT")]
    only_splits: Vec<String>,
    /// Chunk compression: zstd (default), lz4 or none.
    #[arg(long, default_value = "zstd")]
    compression: String,
    /// Logs recorded from one SUMO run, each from its own SDV in the same traffic.
    #[arg(long, default_value_t = 8)]
    sdvs_per_run: usize,
    /// Seconds of traffic simulated before each log starts.
    #[arg(long, default_value_t = 60.0)]
    warmup: f64,
    /// Moving vehicles per km of vehicle lane when recording starts (12 is busy city
    /// traffic; SUMO's junctions start to lock up above about 20 on some networks).
    #[arg(long, default_value_t = 12.0, value_name = "PER_KM")]
    vehicle_density: f64,
    /// Share of kerb-side parking slots near the SDV's route that hold a parked vehicle.
    #[arg(long, default_value_t = 0.45, value_name = "SHARE")]
    parked_fraction: f64,
}

pub fn run(args: SimArgs) -> Result<Outcome> {
    let sensor = match args.sensor.as_str() {
        "vlp32c" => SensorModel::vlp32c(),
        "hdl64e" => SensorModel::hdl64e(),
        "test" => SensorModel::test_sensor(),
        other => bail!("unknown sensor `{other}` (expected vlp32c, hdl64e or test)"),
    };
    let Some(compression) = Compression::parse(&args.compression) else {
        bail!("unknown compression `{}` (expected zstd, lz4 or none)", args.compression);
    };
    if args.logs == 0 {
        bail!("--logs must be at least 1");
    }
    if !(args.seconds > 0.0 && args.seconds <= 3600.0) {
        bail!("--seconds must be in (0, 3600], got {}", args.seconds);
    }
    if !SPLITS.contains(&args.split.as_str()) {
        bail!("--split must be train, val or test, got `{}`", args.split);
    }
    let mut cfg = FleetConfig::new(&args.network, args.logs, &args.out);
    cfg.seconds = args.seconds;
    cfg.seed = args.seed;
    cfg.sensor = sensor;
    cfg.networks = args.networks;
    cfg.single_network_split = args.split;
    cfg.write.compression = compression;
    cfg.warmup_s = args.warmup;
    if !(args.vehicle_density.is_finite() && (0.0..=140.0).contains(&args.vehicle_density)) {
        bail!(
            "--vehicle-density must be within [0, 140] vehicles per km (jam density), got {}",
            args.vehicle_density
        );
    }
    if !(0.0..=1.0).contains(&args.parked_fraction) {
        bail!("--parked-fraction must be within [0, 1], got {}", args.parked_fraction);
    }
    cfg.vehicle_density_per_km = args.vehicle_density;
    cfg.parked_fraction = args.parked_fraction;
    if !(1..=16).contains(&args.sdvs_per_run) {
        bail!("--sdvs-per-run must be within [1, 16], got {}", args.sdvs_per_run);
    }
    cfg.sdvs_per_run = args.sdvs_per_run;
    if let Some(bad) = args.only_splits.iter().find(|s| !SPLITS.contains(&s.as_str())) {
        bail!("--only-splits takes train, val and test, got `{bad}`");
    }
    if !args.only_splits.is_empty() {
        cfg.only_splits = args.only_splits;
    }
    let planned = log_splits(&cfg)?.iter().filter(|s| cfg.only_splits.contains(s)).count();
    if planned == 0 {
        bail!(
            "none of the {} logs is in --only-splits {} (for a single network, its split is --split)",
            args.logs,
            cfg.only_splits.join(",")
        );
    }
    if let Some(jobs) = args.jobs {
        cfg.jobs = jobs.max(1);
    }

    let bar = ProgressBar::new(planned as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} simulating [{bar:30}] {pos}/{len} logs  {elapsed_precise} (eta {eta})  {msg}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.enable_steady_tick(std::time::Duration::from_millis(250));
    let started = std::time::Instant::now();
    let outcomes = simulate_fleet(&cfg, &|o| {
        match &o.result {
            Ok(f) => bar.suspend(|| {
                eprintln!(
                    "{}: {} frames, {:.1} MB, {:.1} s ({:.1} s in SUMO)",
                    o.plan.log_id,
                    f.frames,
                    f.bytes as f64 / 1e6,
                    f.total_s,
                    f.sumo_s
                )
            }),
            Err(e) => bar.suspend(|| eprintln!("failed: {}: {}", o.plan.path.display(), one_line(e))),
        }
        bar.inc(1);
    })?;
    bar.finish_and_clear();

    let ok: Vec<_> = outcomes.iter().filter_map(|o| o.result.as_ref().ok()).collect();
    // A fold from +0: an empty f64 `sum` is -0, which prints as "-0".
    let seconds = ok.iter().map(|f| f.frames as f64 * 0.1).fold(0.0, |a, b| a + b);
    let bytes: u64 = ok.iter().map(|f| f.bytes).sum();
    let wall = started.elapsed().as_secs_f64();
    outln!(
        "{} logs written to {} ({:.0} log-s, {:.1} MB, {:.1} log-s per wall-s on {} jobs)",
        ok.len(),
        args.out.display(),
        seconds,
        bytes as f64 / 1e6,
        seconds / wall,
        cfg.jobs
    )?;
    let failed = outcomes.len() - ok.len();
    if failed > 0 {
        eprintln!("{failed} logs failed (listed above)");
        return Ok(Outcome::PartialFailure);
    }
    Ok(Outcome::Success)
}
