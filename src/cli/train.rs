//! `sdvsearch train`: train the universal embedding network, or add attributes to a
//! trained one (continual learning).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use super::Outcome;
use crate::index::build::find_logs;
use crate::labels::Attribute;
use crate::model::LossConfig;
use crate::model::{Checkpoint, EmbeddingNet, ModelConfig, TrainingRecord};
use crate::train::{train, Augment, Dataset, TrainConfig};

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Training logs: directories (searched recursively for *.mcap and *.frames) or
    /// files: MCAP logs, or frames files made by `sdvsearch rasterize` (rasterized once,
    /// with their own frame stride).
    #[arg(long, num_args = 1.., value_name = "DIR", required = true)]
    logs: Vec<PathBuf>,
    /// The checkpoint directory to write (model.safetensors + model.json, and the
    /// optimizer state for --resume).
    #[arg(long)]
    out: PathBuf,
    /// Network and rasterization preset: `paper` or `small`.
    #[arg(long, default_value = "paper")]
    preset: String,
    /// Inputs: `lidar+map`, `lidar` or `map` (the input ablation).
    #[arg(long, default_value = "lidar+map")]
    inputs: String,
    /// Embedding size De (default: the preset's).
    #[arg(long)]
    embedding_dim: Option<usize>,
    /// Attributes to train, comma-separated (default: the paper's 15 of table 1).
    #[arg(long, value_delimiter = ',', value_parser = super::render::parse_attribute)]
    attributes: Vec<Attribute>,
    /// Continue from this checkpoint: its backbone is frozen and only the rows of A for
    /// --add are trained.
    #[arg(long, value_name = "CKPT", requires = "add")]
    from: Option<PathBuf>,
    /// Start from this checkpoint's weights and train all of them (a fresh optimizer and
    /// schedule): a longer or second run on top of an earlier one. Takes the
    /// checkpoint's attributes unless --attributes names some of them.
    #[arg(long, value_name = "CKPT", conflicts_with_all = ["from", "preset", "inputs", "embedding_dim"])]
    init: Option<PathBuf>,
    /// With --init: append a coarser stage (half the last one's resolution, its widths) to
    /// both backbones, its convolutions fresh and its parts of the header zero, so the
    /// network starts out computing exactly what CKPT computes and grows its receptive
    /// field from there.
    #[arg(long, requires = "init")]
    add_stage: bool,
    /// The LiDAR backbone's channels per stage (comma-separated; default: the preset's).
    /// With --init, each at least the checkpoint's: the network is widened, the new
    /// channels fresh and read through zero weights, so it starts out computing what CKPT
    /// computes (`EmbeddingNet::widen`).
    #[arg(long, value_delimiter = ',', value_name = "WIDTHS", conflicts_with = "from")]
    lidar_widths: Vec<usize>,
    /// The map backbone's channels per stage, as --lidar-widths.
    #[arg(long, value_delimiter = ',', value_name = "WIDTHS", conflicts_with = "from")]
    map_widths: Vec<usize>,
    /// Channels of the header's hidden layer, as --lidar-widths.
    #[arg(long, value_name = "CHANNELS", conflicts_with = "from")]
    header_width: Option<usize>,
    /// With --init: re-initialise the channels of the backbones' convolutions that are
    /// never positive on 64 training frames (dead ReLUs, which nothing trains), with the
    /// weights that read them zero, so the network starts out computing what CKPT does.
    #[arg(long, requires = "init")]
    revive_dead: bool,
    /// With --init: remove the map backbone, for a LiDAR-only network that tags logs
    /// without an HD map. The map's mean contribution on 64 training frames is folded into
    /// the LiDAR backbone's header biases, so training starts from CKPT's function on an
    /// average map rather than from scratch.
    #[arg(long, requires = "init")]
    drop_map: bool,
    /// Attributes to add to --from's checkpoint, comma-separated.
    #[arg(long, value_delimiter = ',', value_parser = super::render::parse_attribute, requires = "from")]
    add: Vec<Attribute>,
    /// Seed of the initial weights and of the batches (the same seed, the same weights).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Frames per training step.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Peak learning rate (Adam), reached after the warm-up and decayed by a cosine.
    #[arg(long, default_value_t = 2e-3)]
    lr: f64,
    /// Steps of linear learning-rate warm-up at the start of each stage (at most a quarter
    /// of the stage).
    #[arg(long, default_value_t = 100)]
    warmup_steps: usize,
    /// Stage 1 (densities only) steps.
    #[arg(long, default_value_t = 300)]
    stage1_steps: usize,
    /// Stage 2 (every attribute) steps.
    #[arg(long, default_value_t = 3000)]
    stage2_steps: usize,
    /// Use every N-th frame of each log (consecutive frames are nearly the same).
    #[arg(long, default_value_t = 5)]
    frame_stride: usize,
    #[command(flatten)]
    truth: super::GroundTruthArgs,
    #[command(flatten)]
    sources: super::sources::SourceArgs,
    /// Save a checkpoint every N steps.
    #[arg(long, default_value_t = 100)]
    save_every: usize,
    /// Continue the run in --out from its last saved step.
    #[arg(long)]
    resume: bool,
    /// Weight of the discrete tags' cross-entropy.
    #[arg(long, default_value_t = LossConfig::default().discrete_weight)]
    discrete_weight: f64,
    /// Weight of speed's smooth L1.
    #[arg(long, default_value_t = LossConfig::default().speed_weight)]
    speed_weight: f64,
    /// Weight of the densities' per-pixel smooth L1.
    #[arg(long, default_value_t = LossConfig::default().density_pixel_weight)]
    density_pixel_weight: f64,
    /// Weight of the densities' smooth L1 after sum-pooling over the scene.
    #[arg(long, default_value_t = LossConfig::default().density_sum_weight)]
    density_sum_weight: f64,
    /// Smooth L1's beta for the densities' per-pixel term.
    #[arg(long, default_value_t = LossConfig::default().density_beta)]
    density_beta: f64,
    /// Weight of the densities' smooth L1 after sum-pooling over tiles (0: none).
    #[arg(long, default_value_t = LossConfig::default().density_tile_weight)]
    density_tile_weight: f64,
    /// Side of the tiles of --density-tile-weight, in cells of the output grid.
    #[arg(long, default_value_t = LossConfig::default().density_tile)]
    density_tile: usize,
    /// Stop (and save) after this many steps of this run; continue later with --resume.
    #[arg(long, value_name = "STEPS")]
    stop_after: Option<usize>,
    /// Rotate each training frame's whole scene (inputs and targets) by an angle drawn
    /// from ±this many degrees (0: never).
    #[arg(long, default_value_t = 0.0, value_name = "DEGREES")]
    augment_rotate: f64,
    /// Mirror each training frame left to right with this probability, the left/right
    /// attributes and turn-lane channels swapped (0: never).
    #[arg(long, default_value_t = 0.0, value_name = "P")]
    augment_flip: f64,
    /// Empty each occupied LiDAR cell of a training frame with this probability (0: never).
    #[arg(long, default_value_t = 0.0, value_name = "P")]
    augment_lidar_dropout: f64,
}

pub fn run(args: TrainArgs) -> Result<Outcome> {
    let command = std::iter::once("sdvsearch".to_string())
        .chain(std::env::args().skip(1))
        .collect::<Vec<_>>()
        .join(" ");
    // The network: a continued checkpoint or a fresh one.
    let (mut net, attributes, freeze, from) = match (&args.from, &args.init) {
        (_, Some(init)) => {
            let mut net = Checkpoint::load(init)?.net;
            // The weights will change: the old decision offsets no longer apply.
            net.calibration = None;
            if args.drop_map {
                // Refused before the training set is read.
                net.check_drop_map()?;
            }
            if args.add_stage {
                let before = net.config.stages();
                let added = net.add_stage(args.seed)?;
                eprintln!(
                    "added stage {before} to both backbones ({} new parameters, {} of them)",
                    added.len(),
                    added.iter().map(|n| net.params()[n].elem_count()).sum::<usize>()
                );
            }
            if !args.lidar_widths.is_empty() || !args.map_widths.is_empty() || args.header_width.is_some() {
                let c = net.config.clone();
                let pick = |w: &Vec<usize>, old: Vec<usize>| if w.is_empty() { old } else { w.clone() };
                let (lidar, map) =
                    (pick(&args.lidar_widths, c.lidar_widths), pick(&args.map_widths, c.map_widths));
                let params = net.num_params();
                let changed =
                    net.widen(&lidar, &map, args.header_width.unwrap_or(c.header_width), args.seed)?;
                for w in &changed {
                    let ((i0, o0), (i1, o1)) = (w.before, w.after);
                    eprintln!("widened {} from {i0} -> {o0} to {i1} -> {o1} channels", w.layer);
                }
                eprintln!("widened the network from {params} to {} parameters", net.num_params());
            }
            let attributes = if args.attributes.is_empty() {
                net.attributes().to_vec()
            } else {
                for a in &args.attributes {
                    if !net.attributes().contains(a) {
                        bail!(
                            "{}: has no embedding for `{a}` (add it with --from ... --add)",
                            init.display()
                        );
                    }
                }
                args.attributes.clone()
            };
            (net, attributes, false, Some(init.display().to_string()))
        }
        (Some(from), None) => {
            let ckpt = Checkpoint::load(from)?;
            let mut net = ckpt.net;
            let added = net.add_attributes(&args.add, args.seed)?;
            if added.is_empty() {
                bail!("{}: already has embeddings for every attribute given to --add", from.display());
            }
            (net, added, true, Some(from.display().to_string()))
        }
        (None, None) => {
            let mut cfg = ModelConfig::preset(&args.preset)?;
            match args.inputs.as_str() {
                "lidar+map" | "both" => {}
                "lidar" => cfg.use_map = false,
                "map" => cfg.use_lidar = false,
                other => bail!("--inputs {other}: expected lidar+map, lidar or map"),
            }
            if let Some(d) = args.embedding_dim {
                cfg.embedding_dim = d;
            }
            if !args.lidar_widths.is_empty() {
                cfg.lidar_widths = args.lidar_widths.clone();
            }
            if !args.map_widths.is_empty() {
                cfg.map_widths = args.map_widths.clone();
            }
            cfg.header_width = args.header_width.unwrap_or(cfg.header_width);
            let attributes = if args.attributes.is_empty() {
                Attribute::ALL.iter().copied().filter(|a| a.is_original()).collect()
            } else {
                args.attributes.clone()
            };
            (EmbeddingNet::new(cfg, &attributes, args.seed)?, attributes, false, None)
        }
    };
    let raster = net.raster.clone();
    let (paths, frames_files) = training_inputs(&args.logs)?;
    eprintln!(
        "network: {} inputs, De {}, {} parameters, {:.2} GFLOP per frame; {} logs{}",
        net.config.inputs_name(),
        net.config.embedding_dim,
        net.num_params(),
        2.0 * net.macs_per_frame() as f64 / 1e9,
        paths.len(),
        if frames_files.is_empty() {
            String::new()
        } else {
            format!(", {} frames files", frames_files.len())
        }
    );
    let (data, skipped_here) = training_set(&paths, &frames_files, &raster, &net.config.raster, &args)?;
    for (p, why) in &data.skipped {
        eprintln!("{}", super::skipped_line(p, why));
    }
    if data.samples.is_empty() {
        bail!("no usable training frames");
    }
    let used_logs = data.logs.len() - data.skipped.len();
    eprintln!(
        "training set: {} frames from {} logs ({:.0} MB in memory, {:.0} MB unpacked)",
        data.samples.len(),
        used_logs,
        data.memory_bytes() as f64 / 1e6,
        data.unpacked_bytes() as f64 / 1e6
    );
    if args.drop_map {
        drop_map(&mut net, &data)?;
    }
    if args.revive_dead {
        revive_dead(&mut net, &data, args.seed)?;
    }
    let cfg = TrainConfig {
        seed: args.seed,
        batch: args.batch.max(1),
        lr: args.lr,
        warmup_steps: args.warmup_steps,
        final_lr_fraction: 0.05,
        stage1_steps: if freeze { 0 } else { args.stage1_steps },
        stage2_steps: args.stage2_steps,
        attributes,
        freeze_backbone: freeze,
        loss: LossConfig {
            discrete_weight: args.discrete_weight,
            speed_weight: args.speed_weight,
            density_pixel_weight: args.density_pixel_weight,
            density_sum_weight: args.density_sum_weight,
            density_beta: args.density_beta,
            density_tile_weight: args.density_tile_weight,
            density_tile: args.density_tile.max(1),
            ..LossConfig::default()
        },
        save_every: args.save_every,
        augment: Augment {
            rotate_deg: args.augment_rotate,
            flip: args.augment_flip,
            lidar_dropout: args.augment_lidar_dropout,
        },
    };
    cfg.augment.validate()?;
    let record = TrainingRecord {
        command,
        seed: args.seed,
        frames: data.samples.len(),
        logs: used_logs,
        from,
        ..Default::default()
    };
    let bar = ProgressBar::new(cfg.total_steps() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} training [{bar:30}] {pos}/{len} steps  {msg}  {elapsed_precise} (eta {eta})",
        )?
        .progress_chars("=> "),
    );
    let mut last_print = std::time::Instant::now();
    let verbose = std::env::var_os("SDVSEARCH_TRAIN_LOG").is_some();
    let summary = train(&mut net, &data, &cfg, &args.out, args.resume, args.stop_after, record, &mut |r| {
        bar.set_position(r.step as u64);
        bar.set_message(format!(
            "stage {} lr {:.1e} loss {:.4} (tags {:.4} speed {:.4} densities {:.4})",
            r.stage, r.lr, r.loss.total, r.loss.discrete, r.loss.speed, r.loss.density
        ));
        if verbose && (last_print.elapsed().as_secs() >= 30 || r.step == r.total) {
            last_print = std::time::Instant::now();
            bar.suspend(|| {
                eprintln!(
                    "step {}/{} stage {} lr {:.2e} loss {:.4} tags {:.4} speed {:.4} densities {:.4} ({:.0} s)",
                    r.step, r.total, r.stage, r.lr, r.loss.total, r.loss.discrete, r.loss.speed, r.loss.density, r.seconds
                )
            });
        }
    })
    .with_context(|| format!("training into {}", args.out.display()))?;
    bar.finish_and_clear();
    eprintln!(
        "trained {} steps{} in {:.0} s ({:.2} s/step{}); loss over the last 50 steps {:.4}; checkpoint {}",
        summary.steps - summary.resumed_from,
        if summary.resumed_from > 0 {
            format!(" (resumed at {})", summary.resumed_from)
        } else {
            String::new()
        },
        summary.seconds_here,
        summary.seconds_here / (summary.steps - summary.resumed_from).max(1) as f64,
        if summary.resumed_from > 0 {
            format!("; {:.0} s of training in all", summary.seconds)
        } else {
            String::new()
        },
        summary.final_loss,
        args.out.display()
    );
    // Like every batch command: exit code 2 when an input was skipped (reported above), once
    // the rest is done. Logs a frames file left out when it was made were reported then.
    Ok(if skipped_here == 0 { Outcome::Success } else { Outcome::PartialFailure })
}

/// The MCAP logs and the frames files that `--logs` names, each list sorted within a
/// directory and in command-line order across them.
pub(crate) fn training_inputs(roots: &[PathBuf]) -> Result<(Vec<PathBuf>, Vec<PathBuf>)> {
    let (mut logs, mut frames) = (Vec::new(), Vec::new());
    for root in roots {
        if root.is_file() {
            if root.extension().is_some_and(|e| e == crate::train::frames::EXTENSION) {
                frames.push(root.clone());
            } else {
                logs.push(root.clone());
            }
            continue;
        }
        logs.extend(find_logs(root)?);
        frames.extend(
            crate::inspect::find_files(root, crate::train::frames::EXTENSION)
                .with_context(|| format!("{}: cannot list", root.display()))?,
        );
    }
    if logs.is_empty() && frames.is_empty() {
        bail!(
            "no logs (*.mcap) or frames files (*.frames) under {}",
            roots.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        );
    }
    Ok((logs, frames))
}

/// [`Dataset::build`] with a progress bar.
pub(crate) fn rasterize_logs(
    logs: &[PathBuf],
    read: &crate::log::read::ReadOptions,
    raster: &crate::raster::RasterConfig,
    frame_stride: usize,
    min_lidar_points: usize,
    noise: Option<&crate::raster::SensorNoise>,
) -> Result<Dataset> {
    let bar = ProgressBar::new(logs.len() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} rasterizing [{bar:30}] {pos}/{len} logs  {elapsed_precise} (eta {eta})",
        )?
        .progress_chars("=> "),
    );
    let data = Dataset::build(logs, read, raster, frame_stride, min_lidar_points, noise, &|_| bar.inc(1));
    bar.finish_and_clear();
    Ok(data)
}

/// Rasterizes the logs and loads the frames files (which must have been rasterized on the
/// network's grid, with the same ground truth), in that order; and how many of the logs and
/// frames files were skipped.
fn training_set(
    logs: &[PathBuf],
    frames_files: &[PathBuf],
    raster: &crate::raster::RasterConfig,
    preset: &str,
    args: &TrainArgs,
) -> Result<(Dataset, usize)> {
    let min_points = args.truth.min_lidar_points;
    let mut data = if logs.is_empty() {
        Dataset { raster: raster.clone(), logs: Vec::new(), samples: Vec::new(), skipped: Vec::new() }
    } else {
        rasterize_logs(logs, &args.sources.read_options(), raster, args.frame_stride, min_points, None)?
    };
    let mut skipped = data.skipped.len();
    // A damaged frames file is skipped and reported, as a damaged log is; one made on
    // another grid or ground truth is the command's mistake and stops it.
    for path in frames_files {
        let header = match crate::train::frames::read_header(path) {
            Ok(header) => header,
            Err(e) => {
                eprintln!("skipped: {e:#}");
                skipped += 1;
                continue;
            }
        };
        if header.raster != *raster {
            bail!(
                "{}: rasterized at the `{}` preset, which is not this network's grid (`{preset}`)",
                path.display(),
                header.preset
            );
        }
        if header.min_lidar_points != min_points {
            bail!(
                "{}: its targets are the actors with at least {} LiDAR returns, --min-lidar-points is {min_points}",
                path.display(),
                header.min_lidar_points
            );
        }
        let bar = ProgressBar::new_spinner();
        bar.set_message(format!("loading {}", path.display()));
        let loaded = crate::train::frames::load(path, &mut || bar.inc(1));
        bar.finish_and_clear();
        let (more, header) = match loaded {
            Ok(loaded) => loaded,
            Err(e) => {
                eprintln!(
                    "skipped: {e:#} (the whole file, {} logs; `sdvsearch rasterize` writes it again)",
                    header.logs.len() - header.skipped.len()
                );
                skipped += 1;
                continue;
            }
        };
        eprintln!(
            "{}: {} frames from {} logs (every {} frames)",
            path.display(),
            more.samples.len(),
            more.logs.len() - more.skipped.len(),
            header.frame_stride
        );
        data.append(more);
    }
    Ok((data, skipped))
}

/// `count` frames (at most every frame) spread evenly over the training set, for what a
/// surgery measures of the network before training.
fn spread_frames(data: &Dataset, count: usize) -> Vec<usize> {
    let n = data.samples.len();
    let count = count.min(n);
    (0..count).map(|i| i * n / count).collect()
}

/// `--drop-map`: the map backbone's mean header parts on 64 frames spread over the
/// training set, folded into the LiDAR backbone's before the map backbone goes.
fn drop_map(net: &mut EmbeddingNet, data: &Dataset) -> Result<()> {
    let frames = spread_frames(data, 64);
    let mut sums: Vec<Vec<f64>> = Vec::new();
    for batch in frames.chunks(8) {
        let (_, map) = data.inputs(batch)?;
        let means = net.map_header_means(&map.into_tensor()?)?;
        sums.resize_with(means.len(), Vec::new);
        for (sum, m) in sums.iter_mut().zip(&means) {
            sum.resize(m.len(), 0.0);
            sum.iter_mut().zip(m).for_each(|(s, &m)| *s += m as f64 * batch.len() as f64);
        }
    }
    let means: Vec<Vec<f32>> =
        sums.iter().map(|s| s.iter().map(|&v| (v / frames.len().max(1) as f64) as f32).collect()).collect();
    let removed = net.drop_map(&means)?;
    eprintln!(
        "dropped the map backbone ({removed} parameters; its mean on {} frames folded into the LiDAR header)",
        frames.len()
    );
    Ok(())
}

/// `--revive-dead`: the dead channels on 64 frames spread over the training set.
fn revive_dead(net: &mut EmbeddingNet, data: &Dataset, seed: u64) -> Result<()> {
    let frames = spread_frames(data, 64);
    let mut maxima: std::collections::BTreeMap<String, Vec<f32>> = Default::default();
    for batch in frames.chunks(8) {
        let (lidar, map) = data.inputs(batch)?;
        let (lidar, map) = (net.config.use_lidar.then_some(lidar), net.config.use_map.then_some(map));
        for (layer, m) in net.channel_maxima_of(lidar, map)? {
            let acc = maxima.entry(layer).or_insert_with(|| vec![f32::NEG_INFINITY; m.len()]);
            acc.iter_mut().zip(&m).for_each(|(a, b)| *a = a.max(*b));
        }
    }
    let revived = net.revive_dead_channels(&maxima, seed)?;
    if revived.is_empty() {
        eprintln!("no dead channels on {} frames", frames.len());
    }
    for (layer, count) in revived {
        eprintln!("{layer}: {count} of its {} channels were dead; revived", maxima[&layer].len());
    }
    Ok(())
}
