//! `sdvsearch rasterize`: rasterize training logs once into a frames file, which
//! `sdvsearch train --logs` reads in place of the logs.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

use super::Outcome;
use crate::model::ModelConfig;
use crate::raster::SensorNoise;
use crate::train::frames::{self, FramesHeader};

#[derive(Args, Debug)]
pub struct RasterizeArgs {
    /// Training logs: directories (searched recursively for *.mcap) or files.
    #[arg(long, num_args = 1.., value_name = "DIR", required = true)]
    logs: Vec<PathBuf>,
    /// The frames file to write (by convention `NAME.frames`).
    #[arg(long)]
    out: PathBuf,
    /// Rasterization preset: `paper` or `small` (that of the network to be trained).
    #[arg(long, default_value = "paper")]
    preset: String,
    /// Keep every N-th frame of each log (as `train --frame-stride`).
    #[arg(long, default_value_t = 5)]
    frame_stride: usize,
    #[command(flatten)]
    truth: super::GroundTruthArgs,
    #[command(flatten)]
    sources: super::sources::SourceArgs,
    /// Sensor noise for training frames: the standard deviation of each return's range
    /// error, metres (0: none).
    #[arg(long, default_value_t = 0.0, value_name = "METRES")]
    noise_range: f64,
    /// Sensor noise: the probability that a return is lost (0: none).
    #[arg(long, default_value_t = 0.0, value_name = "P")]
    noise_dropout: f64,
    /// Sensor noise: the standard deviation of each sweep's timestamp error, ms (0: none).
    #[arg(long, default_value_t = 0.0, value_name = "MS")]
    noise_timing: f64,
    /// The seed of the sensor noise.
    #[arg(long, default_value_t = 0)]
    noise_seed: u64,
}

pub fn run(args: RasterizeArgs) -> Result<Outcome> {
    let config = ModelConfig::preset(&args.preset)?;
    let raster = config.raster_config()?;
    let (paths, frames_files) = super::train::training_inputs(&args.logs)?;
    if let Some(f) = frames_files.first() {
        bail!("{}: already a frames file; give `rasterize` MCAP logs", f.display());
    }
    if args.out.extension().is_none_or(|e| e != frames::EXTENSION) {
        bail!("--out {}: a frames file's name ends in .{}", args.out.display(), frames::EXTENSION);
    }
    let noise = SensorNoise {
        range_sigma_m: args.noise_range,
        point_dropout: args.noise_dropout,
        timing_sigma_ms: args.noise_timing,
        seed: args.noise_seed,
    };
    noise.validate()?;
    let noise = (!noise.is_none()).then_some(noise);
    let data = super::train::rasterize_logs(
        &paths,
        &args.sources.read_options(),
        &raster,
        args.frame_stride,
        args.truth.min_lidar_points,
        noise.as_ref(),
    )?;
    for (p, why) in &data.skipped {
        eprintln!("{}", super::skipped_line(p, why));
    }
    if data.samples.is_empty() {
        bail!("no usable training frames in {} logs", paths.len());
    }
    let mut header = FramesHeader::new(&args.preset, &data, args.frame_stride, args.truth.min_lidar_points);
    header.sensor_noise = noise;
    let bytes = frames::save(&data, &header, &args.out)?;
    outln!(
        "rasterized {} frames from {} logs into {} ({:.1} MB; {:.1} MB unpacked)",
        data.samples.len(),
        paths.len() - data.skipped.len(),
        args.out.display(),
        bytes as f64 / 1e6,
        data.unpacked_bytes() as f64 / 1e6
    )?;
    Ok(if data.skipped.is_empty() { Outcome::Success } else { Outcome::PartialFailure })
}
