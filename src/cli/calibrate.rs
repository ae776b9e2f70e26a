//! `sdvsearch calibrate`: choose the decision threshold of each discrete tag of a
//! checkpoint, and its vehicle threshold (the vehicle density at which pooling reads vehicle
//! tags), on held-out calibration logs and store them in the checkpoint's `model.json`.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use super::Outcome;
use crate::eval::calibrate;
use crate::index::build::find_logs;
use crate::model::{checkpoint, Checkpoint};

#[derive(Args, Debug)]
pub struct CalibrateArgs {
    /// The checkpoint directories to calibrate (each one's model.json is rewritten; the
    /// weights and the backbone hash do not change). Repeat for several: each log is read
    /// once for all of them.
    #[arg(long, value_name = "CKPT", required = true)]
    checkpoint: Vec<PathBuf>,
    /// Calibration logs (directories or files): held out from training and from the
    /// test split.
    #[arg(long, num_args = 1.., value_name = "DIR", required = true)]
    logs: Vec<PathBuf>,
    /// Use every N-th frame (with a full sweep history).
    #[arg(long, default_value_t = 5)]
    frame_stride: usize,
    #[command(flatten)]
    truth: super::GroundTruthArgs,
    #[command(flatten)]
    sources: super::sources::SourceArgs,
}

pub fn run(args: CalibrateArgs) -> Result<Outcome> {
    let command = std::iter::once("sdvsearch".to_string())
        .chain(std::env::args().skip(1))
        .collect::<Vec<_>>()
        .join(" ");
    let mut ckpts = Vec::new();
    for p in &args.checkpoint {
        ckpts.push(Checkpoint::load(p)?);
    }
    let grid = ckpts.first().map(|c| c.net.raster.output);
    let mut logs = Vec::new();
    for d in &args.logs {
        logs.extend(find_logs(d)?);
    }
    if logs.is_empty() {
        bail!("no logs (*.mcap) under the --logs given");
    }
    let bar = ProgressBar::new(logs.len() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} calibrating [{bar:30}] {pos}/{len} logs  {elapsed_precise} (eta {eta})",
        )?
        .progress_chars("=> "),
    );
    let (calibrations, skipped) = calibrate(
        &logs,
        &args.sources.read_options(),
        ckpts,
        args.frame_stride,
        args.truth.min_lidar_points,
        command,
        &|_| bar.inc(1),
    )?;
    bar.finish_and_clear();
    for (p, why) in &skipped {
        eprintln!("{}", super::skipped_line(p, why));
    }
    if calibrations.first().is_none_or(|c| c.logs == 0) {
        bail!("no usable calibration log");
    }
    for (dir, calibration) in args.checkpoint.iter().zip(calibrations) {
        outln!("{}:", dir.display())?;
        outln!(
            "  {:<22} {:>9} {:>10} {:>10} {:>10} {:>9} {:>7}",
            "attribute",
            "threshold",
            "F1 at 0.5",
            "F1 chosen",
            "F1 all on",
            "positive",
            "truth"
        )?;
        for (a, c) in &calibration.attributes {
            outln!(
                "  {:<22} {:>9.3} {:>10.1} {:>10.1} {:>10.1} {:>8.1}% {:>6.1}%{}",
                a.name(),
                c.threshold,
                c.f1_before,
                c.f1_after,
                c.f1_always_positive(),
                c.positive_pct,
                c.truth_pct,
                if c.no_skill() { "  (no better than all on)" } else { "" }
            )?;
        }
        if let (Some(tau), Some(grid)) = (calibration.vehicle_threshold, grid) {
            outln!(
                "  vehicle threshold {tau:.5} (vehicle density per cell; the ground truth's is {:.5})",
                crate::labels::vehicle_cell_threshold(&grid)
            )?;
        }
        let logs = calibration.logs;
        // Reloaded: the weights are rewritten as they were, model.json with the calibration.
        let mut ckpt = Checkpoint::load(dir)?;
        let training = ckpt.meta.training.clone();
        ckpt.net.calibration = Some(calibration);
        checkpoint::save(&ckpt.net, dir, training)?;
        outln!("  calibrated on {logs} logs; thresholds stored in {}", dir.join("model.json").display())?;
    }
    Ok(if skipped.is_empty() { Outcome::Success } else { Outcome::PartialFailure })
}
