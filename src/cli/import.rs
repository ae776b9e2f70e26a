//! `sdvsearch import av2`: public datasets' logs into the project's log format.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::{Args, Subcommand};

use super::Outcome;
use crate::import::av2::{import_log, ImportOptions};
use crate::log::write::{Compression, WriteOptions};

#[derive(Args, Debug)]
pub struct ImportArgs {
    #[command(subcommand)]
    source: Source,
}

#[derive(Subcommand, Debug)]
enum Source {
    /// Argoverse 2 sensor-dataset logs (one directory per log) into OUT/<log id>.mcap.
    Av2(Av2Args),
}

#[derive(Args, Debug)]
pub struct Av2Args {
    /// The log directories (each with sensors/lidar/, city_SE3_egovehicle.feather,
    /// calibration/, map/ and, when annotated, annotations.feather).
    #[arg(required = true, value_name = "LOG_DIR")]
    logs: Vec<PathBuf>,
    /// The directory to write the logs to (created if missing).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// The split to record in each log's metadata: train, val or test (default: none).
    #[arg(long, default_value = "")]
    split: String,
    /// Chunk compression: zstd (default), lz4 or none.
    #[arg(long, default_value = "zstd")]
    compression: String,
}

pub fn run(args: ImportArgs) -> Result<Outcome> {
    match args.source {
        Source::Av2(a) => run_av2(a),
    }
}

fn run_av2(args: Av2Args) -> Result<Outcome> {
    if !["", "train", "val", "test"].contains(&args.split.as_str()) {
        bail!("--split must be train, val or test, got `{}`", args.split);
    }
    let Some(compression) = Compression::parse(&args.compression) else {
        bail!("unknown compression `{}` (expected zstd, lz4 or none)", args.compression);
    };
    let opts =
        ImportOptions { split: args.split, write: WriteOptions { compression, ..WriteOptions::default() } };
    // Two directories of the same name would write the same OUT/<log id>.mcap.
    let mut seen: BTreeMap<std::ffi::OsString, PathBuf> = BTreeMap::new();
    let (mut imported, mut failed) = (0usize, 0usize);
    for dir in &args.logs {
        if let Some(name) = dir.file_name() {
            if let Some(first) = seen.get(name) {
                eprintln!(
                    "{}",
                    super::skipped_line(
                        dir,
                        &format!(
                            "the same log id as {} (both would be written to one file)",
                            first.display()
                        )
                    )
                );
                failed += 1;
                continue;
            }
            seen.insert(name.to_os_string(), dir.clone());
        }
        match import_log(dir, &args.out, &opts) {
            Ok(done) => {
                imported += 1;
                let skipped: usize = done.skipped_categories.values().sum();
                outln!(
                    "{}: {} sweeps, {} actor frames, {} tracks ({} cuboids of other categories left out), {:.1} MB in, {:.1} MB out",
                    done.path.display(),
                    done.sweeps,
                    done.actor_frames,
                    done.tracks,
                    skipped,
                    done.input_bytes as f64 / 1e6,
                    done.output_bytes as f64 / 1e6
                )?;
                for note in &done.notes {
                    eprintln!("note: {note}");
                }
            }
            Err(e) => {
                failed += 1;
                // The error names a file inside the log directory, or the directory itself.
                if e.path.starts_with(dir) {
                    eprintln!("skipped: {e}");
                } else {
                    eprintln!("{}", super::skipped_line(dir, &e.to_string()));
                }
            }
        }
    }
    outln!("{imported} imported, {failed} failed")?;
    Ok(match (imported, failed) {
        (_, 0) => Outcome::Success,
        (0, _) => Outcome::Failed,
        _ => Outcome::PartialFailure,
    })
}
