//! `sdvsearch index build|rebuild|publish|merge|retag|stats|doc-mapping|export`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

use super::Outcome;
use crate::index::{self, BuildOptions, BuildProgress, BuildReport};
use crate::labels::Attribute;
use crate::model::Checkpoint;
use crate::tagger::{LearnedTagger, MapTags, Tagger, TrackTagger};

#[derive(Args, Debug)]
pub struct IndexArgs {
    #[command(subcommand)]
    command: IndexCommand,
}

#[derive(Subcommand, Debug)]
enum IndexCommand {
    /// Index new and changed logs (unchanged ones are skipped, vanished ones removed).
    Build(BuildArgs),
    /// Re-index everything into a new index, swapped in only when complete.
    Rebuild(BuildArgs),
    /// Put finished splits (`index build --shard I/N` directories) into an index: each
    /// replaces the index's split of the same shard, all in one atomic step.
    Publish(PublishArgs),
    /// Compact the index's parts (its generation and published splits) into one.
    Merge(MergeArgs),
    /// Score new or retrained attributes from stored embeddings (no network run).
    Retag(RetagArgs),
    /// What the index holds and its size per timestep.
    Stats(StatsArgs),
    /// Print the Quickwit index config of the index's documents (JSON).
    DocMapping,
    /// Write the index's documents for another engine: `--ndjson`, one JSON document per
    /// line, for Quickwit's ingest API with the `doc-mapping` config.
    Export(ExportArgs),
}

#[derive(Args, Debug)]
struct ExportArgs {
    /// Newline-delimited JSON (the one format there is; required so that the command
    /// says what it writes).
    #[arg(long, required = true)]
    ndjson: bool,
    /// The index directory.
    #[arg(long, env = "SDVSEARCH_INDEX", default_value = crate::index::DEFAULT_DIR)]
    index: PathBuf,
    /// Write here (written under a hidden name and renamed when complete); default stdout.
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum TaggerKind {
    /// The universal embedding network on raw LiDAR and the map (the default checkpoint
    /// is built in; --checkpoint picks another).
    Learned,
    /// From the log's actor tracks and map, by the ground-truth rules.
    Track,
    /// The track tagger on the actors the LiDAR saw (a return on them in the frame's
    /// newest sweep): the upper bound of a sensor tagger, what `eval-queries` compares
    /// against by default.
    TrackObserved,
}

#[derive(Args, Debug)]
struct BuildArgs {
    /// Log directories (searched recursively for *.mcap) or log files. `rebuild`
    /// defaults to the directories the index was built from.
    #[arg(long, num_args = 1.., value_name = "DIR")]
    logs: Vec<PathBuf>,
    /// The index directory.
    #[arg(long, env = "SDVSEARCH_INDEX", default_value = crate::index::DEFAULT_DIR)]
    index: PathBuf,
    /// The tagger that computes the scores.
    #[arg(long, value_enum, default_value_t = TaggerKind::Learned)]
    tagger: TaggerKind,
    /// The learned tagger's checkpoint directory (default: the built-in one).
    #[arg(long, value_name = "CKPT")]
    checkpoint: Option<PathBuf>,
    /// Where the learned tagger's `three_way` / `four_way` come from: `rule` (the log's
    /// HD map, the default) or `learned` (the network). Default: what the index was built
    /// with, else `rule`.
    #[arg(long, value_enum, value_name = "FROM")]
    map_tags: Option<MapTags>,
    /// Keep each log's embeddings under INDEX/embeddings/ for `index retag`.
    #[arg(long)]
    keep_embeddings: bool,
    /// Logs tagged in parallel (default: one per core).
    #[arg(long, short = 'j', value_parser = clap::value_parser!(u16).range(1..), value_name = "N")]
    jobs: Option<u16>,
    /// Commit after this many logs (a killed build loses at most these).
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u32).range(1..), value_name = "N")]
    commit_every: u32,
    /// Index only shard I of N (0-based): the logs whose content identity hashes to it,
    /// into an index of their own (a split, for `index publish`).
    #[arg(long, value_name = "I/N")]
    shard: Option<index::Shard>,
    #[command(flatten)]
    sources: super::sources::SourceArgs,
}

#[derive(Args, Debug)]
struct PublishArgs {
    /// Split directories: indexes built with `index build --shard I/N --index SPLIT`.
    #[arg(required = true, num_args = 1.., value_name = "SPLIT")]
    splits: Vec<PathBuf>,
    /// The index directory to publish into (created if missing).
    #[arg(long, env = "SDVSEARCH_INDEX", default_value = crate::index::DEFAULT_DIR)]
    index: PathBuf,
}

#[derive(Args, Debug)]
struct MergeArgs {
    /// The index directory.
    #[arg(long, env = "SDVSEARCH_INDEX", default_value = crate::index::DEFAULT_DIR)]
    index: PathBuf,
}

#[derive(Args, Debug)]
struct StatsArgs {
    /// The index directory.
    #[arg(long, env = "SDVSEARCH_INDEX", default_value = crate::index::DEFAULT_DIR)]
    index: PathBuf,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(args: IndexArgs) -> Result<Outcome> {
    match args.command {
        IndexCommand::Build(a) => run_build(a, false),
        IndexCommand::Rebuild(a) => run_build(a, true),
        IndexCommand::Publish(a) => run_publish(a),
        IndexCommand::Merge(a) => run_merge(a),
        IndexCommand::Retag(a) => run_retag(a),
        IndexCommand::Stats(a) => run_stats(a),
        IndexCommand::Export(a) => run_export(a),
        IndexCommand::DocMapping => {
            outln!("{}", serde_json::to_string_pretty(&index::schema::quickwit_index_config())?)?;
            Ok(Outcome::Success)
        }
    }
}

struct Bar(ProgressBar);

impl BuildProgress for Bar {
    fn start(&self, to_tag: usize) {
        self.0.set_length(to_tag as u64);
    }

    fn done(&self, path: &Path, ok: bool) {
        if !ok {
            self.0.suspend(|| eprintln!("failed: {}", path.display()));
        }
        self.0.inc(1);
    }
}

fn tagger(kind: TaggerKind, checkpoint: Option<&Path>, map_tags: Option<MapTags>) -> Result<Box<dyn Tagger>> {
    Ok(match kind {
        TaggerKind::Learned => Box::new(
            LearnedTagger::new(Checkpoint::load_or_default(checkpoint)?)
                .with_map_tags(map_tags.unwrap_or_default())
                .with_map_less(Checkpoint::lidar_only_model()?),
        ),
        TaggerKind::Track | TaggerKind::TrackObserved => {
            if checkpoint.is_some() {
                bail!("--checkpoint is for the learned tagger");
            }
            if map_tags.is_some() {
                bail!("--map-tags is for the learned tagger (the track tagger reads them off the map)");
            }
            let min_lidar_points =
                if kind == TaggerKind::Track { 0 } else { crate::labels::observed::DEFAULT_MIN_POINTS };
            Box::new(TrackTagger { min_lidar_points, ..TrackTagger::default() })
        }
    })
}

#[derive(Args, Debug)]
struct RetagArgs {
    /// The attributes to score, comma-separated (their embeddings come from --checkpoint).
    #[arg(long = "attr", value_delimiter = ',', required = true, value_parser = super::render::parse_attribute)]
    attributes: Vec<Attribute>,
    /// The checkpoint with the attributes' embeddings; its backbone must be the index's.
    #[arg(long, value_name = "CKPT")]
    checkpoint: Option<PathBuf>,
    /// The index directory.
    #[arg(long, env = "SDVSEARCH_INDEX", default_value = crate::index::DEFAULT_DIR)]
    index: PathBuf,
    /// Commit after this many logs.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..), value_name = "N")]
    commit_every: u32,
}

fn run_retag(args: RetagArgs) -> Result<Outcome> {
    let tagger = LearnedTagger::new(Checkpoint::load_or_default(args.checkpoint.as_deref())?);
    let ckpt = &tagger.checkpoint;
    let mut rows = Vec::new();
    for &a in &args.attributes {
        let row: Vec<f32> = ckpt
            .net
            .attribute_matrix(&[a])
            .and_then(|m| m.flatten_all()?.to_vec1())
            .map_err(|_| anyhow::anyhow!("{}: has no embedding for `{a}`", ckpt.source))?;
        rows.push(index::retag::RetagAttribute { attribute: a, row, logit_offset: ckpt.net.logit_offset(a) });
    }
    let tau = tagger.vehicle_threshold();
    let report =
        index::retag::retag(&args.index, &ckpt.meta.backbone_id, &rows, tau, args.commit_every as usize)?;
    for (path, why) in &report.failed {
        eprintln!("{}", super::skipped_line(path, why));
    }
    if let Some((_, theirs)) = report.other_vehicle_threshold.first() {
        eprintln!(
            "note: {} logs' stored embeddings flag vehicles at density {theirs:.5}, the checkpoint reads them at \
             {tau:.5} (recalibrated since the index was built): their new columns follow the index's threshold; \
             `sdvsearch index rebuild --keep-embeddings` tags them as the checkpoint would",
            report.other_vehicle_threshold.len()
        );
    }
    outln!(
        "{}: retagged {} in {} logs ({} timesteps) in {:.2} s (reading {:.2} s, scoring {:.2} s, writing {:.2} s), {} failed",
        args.index.display(),
        args.attributes.iter().map(|a| a.name()).collect::<Vec<_>>().join(", "),
        report.logs,
        report.steps,
        report.elapsed_s,
        report.read_s,
        report.score_s,
        report.write_s,
        report.failed.len()
    )?;
    Ok(if report.failed.is_empty() { Outcome::Success } else { Outcome::PartialFailure })
}

fn run_export(args: ExportArgs) -> Result<Outcome> {
    debug_assert!(args.ndjson);
    let searcher = index::Searcher::open(&args.index)?;
    let report = match &args.out {
        None => {
            let stdout = std::io::stdout();
            let mut out = std::io::BufWriter::new(stdout.lock());
            match index::export::export_ndjson(&searcher, &mut out) {
                // A closed pipe (`| head`) ends the export quietly, as every command's
                // output does.
                Err(e)
                    if e.downcast_ref::<std::io::Error>()
                        .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe) =>
                {
                    return Ok(Outcome::Success)
                }
                r => r?,
            }
        }
        Some(path) => {
            let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            let tmp = path.with_file_name(format!(".{name}.partial"));
            let file =
                std::fs::File::create(&tmp).with_context(|| format!("{}: cannot create", tmp.display()))?;
            let mut out = std::io::BufWriter::new(file);
            let report = index::export::export_ndjson(&searcher, &mut out)
                .with_context(|| format!("exporting into {}", path.display()));
            drop(out);
            let report = match report {
                Ok(r) => r,
                Err(e) => {
                    let _ = std::fs::remove_file(&tmp);
                    return Err(e);
                }
            };
            std::fs::rename(&tmp, path).with_context(|| format!("{}: cannot write", path.display()))?;
            report
        }
    };
    eprintln!(
        "exported {} logs, {} documents ({:.1} MB) of {}",
        report.logs,
        report.documents,
        report.bytes as f64 / 1e6,
        args.index.display()
    );
    Ok(Outcome::Success)
}

fn run_build(args: BuildArgs, rebuild: bool) -> Result<Outcome> {
    if !rebuild && args.logs.is_empty() {
        bail!("no logs given: `sdvsearch index build --logs DIR`");
    }
    let mut opts = BuildOptions {
        logs: args.logs.clone(),
        commit_every: args.commit_every as usize,
        ..Default::default()
    };
    if let Some(j) = args.jobs {
        opts.jobs = usize::from(j);
    }
    opts.keep_embeddings = args.keep_embeddings;
    opts.shard = args.shard;
    opts.lidar_topic = args.sources.lidar_topic.clone();
    opts.frames = args.sources.frames();
    // Unless given, the map tags come from where the index's did (a rebuild keeps them).
    let recorded = index::Manifest::read(&args.index).ok().flatten().and_then(|m| m.map_tags);
    let map_tags = args.map_tags.or(if args.tagger == TaggerKind::Learned { recorded } else { None });
    let tagger = tagger(args.tagger, args.checkpoint.as_deref(), map_tags)?;
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} indexing [{bar:30}] {pos}/{len} logs  {elapsed_precise} (eta {eta})",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.enable_steady_tick(std::time::Duration::from_millis(250));
    let progress = Bar(bar);
    let report = if rebuild {
        index::rebuild(&args.index, tagger.as_ref(), &opts, &progress)
    } else {
        index::build(&args.index, tagger.as_ref(), &opts, &progress)
    };
    progress.0.finish_and_clear();
    let report = report?;
    print_report(&args.index, &report)?;
    if args.keep_embeddings && !rebuild && report.unchanged > 0 {
        // A build tags only new and changed logs, so only those keep embeddings: say so
        // rather than leave `index retag` to find out.
        let searcher = index::Searcher::open(&args.index)?;
        let mut without = 0;
        for log in searcher.log_refs()? {
            let key = searcher.log(log)?.key;
            if !index::build::embeddings_path(&args.index, &key).is_file() {
                without += 1;
            }
        }
        if without > 0 {
            eprintln!(
                "note: {without} unchanged logs were not tagged, so their embeddings were not kept (only \
                 the logs a build tags keep theirs); `sdvsearch index rebuild --keep-embeddings` keeps every \
                 log's"
            );
        }
    }
    Ok(if report.failed.is_empty() { Outcome::Success } else { Outcome::PartialFailure })
}

fn run_publish(args: PublishArgs) -> Result<Outcome> {
    let r = index::publish(&args.index, &args.splits)?;
    outln!(
        "{}: published {} splits ({} replaced, {} already there); {} splits hold {} logs, {} timesteps",
        args.index.display(),
        r.added.len(),
        r.replaced,
        r.unchanged,
        r.splits,
        r.logs,
        r.steps
    )?;
    Ok(Outcome::Success)
}

fn run_merge(args: MergeArgs) -> Result<Outcome> {
    let r = index::merge(&args.index)?;
    if r.parts == 1 {
        outln!("{}: one part already ({}), nothing to merge", args.index.display(), r.generation)?;
    } else {
        outln!(
            "{}: merged {} parts into {}: {} logs, {} timesteps",
            args.index.display(),
            r.parts,
            r.generation,
            r.logs,
            r.steps
        )?;
    }
    Ok(Outcome::Success)
}

fn print_report(dir: &Path, r: &BuildReport) -> std::io::Result<()> {
    for (path, why) in &r.failed {
        eprintln!("{}", super::skipped_line(path, why));
    }
    for (path, s) in r.skipped.iter().filter(|(_, s)| s.in_gaps() > 0) {
        eprintln!(
            "note: {}: {} timesteps not tagged ({}{})",
            path.display(),
            s.in_gaps(),
            s.first.as_deref().unwrap_or("no reason given"),
            if s.in_gaps() > 1 { ", and the like" } else { "" }
        );
    }
    let at_start: usize = r.skipped.iter().map(|(_, s)| s.at_start).sum();
    if at_start > 0 {
        let logs = r.skipped.iter().filter(|(_, s)| s.at_start > 0).count();
        eprintln!(
            "note: the start of each log, before its first whole sweep history, is not tagged ({at_start} \
             timesteps in {logs} logs)"
        );
    }
    if r.other_shards > 0 {
        eprintln!("note: {} of the logs scanned are other shards' (--shard), left to them", r.other_shards);
    }
    outln!(
        "{}: {} logs scanned: {} added, {} replaced, {} unchanged, {} removed, {} moved, {} failed; {} \
         timesteps written in {:.1} s ({} commits)",
        dir.display(),
        r.scanned,
        r.added,
        r.replaced,
        r.unchanged,
        r.removed,
        r.moved,
        r.failed.len(),
        r.steps,
        r.elapsed_s,
        r.commits
    )
}

fn run_stats(args: StatsArgs) -> Result<Outcome> {
    let s = index::index_stats(&args.index)?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&s)?)?;
        return Ok(Outcome::Success);
    }
    let splits: Vec<String> =
        s.splits.iter().map(|(k, v)| format!("{}: {v}", if k.is_empty() { "-" } else { k })).collect();
    outln!(
        "index       {} ({}, schema v{}, tagger {})",
        args.index.display(),
        s.generation,
        s.schema_version,
        s.tagger
    )?;
    outln!("built from  {}", s.roots.join(", "))?;
    outln!("logs        {} ({}) over {} networks, {:.2} h", s.logs, splits.join(", "), s.networks, s.hours)?;
    if s.models.len() > 1 || s.models.keys().any(|m| m != "-") {
        let models: Vec<String> = s.models.iter().map(|(m, n)| format!("{m}: {n}")).collect();
        outln!("models      {} (logs per model)", models.join(", "))?;
    }
    if s.logs_without_map > 0 {
        outln!(
            "no map      {} logs: map tags (three_way, four_way) and map regions (intersection, crosswalk) absent",
            s.logs_without_map
        )?;
    }
    if s.published_splits > 0 {
        outln!(
            "timesteps   {} in {} segments of {} parts (the generation and {} published splits)",
            s.timesteps,
            s.segments,
            s.published_splits + 1,
            s.published_splits
        )?;
    } else {
        outln!("timesteps   {} in {} segments", s.timesteps, s.segments)?;
    }
    outln!(
        "size        {:.1} MB on disk, {:.1} B per timestep",
        s.disk_bytes as f64 / 1e6,
        s.disk_bytes_per_timestep
    )?;
    outln!(
        "            scores {:.1} B per timestep ({:.1} MB), other fast fields {:.1} MB, terms {:.1} MB, stored {:.1} MB",
        s.score_bytes_per_timestep,
        s.score_bytes as f64 / 1e6,
        s.other_fast_bytes as f64 / 1e6,
        s.terms_bytes as f64 / 1e6,
        s.store_bytes as f64 / 1e6
    )?;
    outln!(
        "            places {:.1} B per timestep ({:.1} MB; {:.1} places per timestep, {:.1} B per place)",
        s.place_bytes_per_timestep,
        s.place_bytes as f64 / 1e6,
        s.places_per_timestep,
        s.place_bytes as f64 / s.places.max(1) as f64
    )?;
    Ok(Outcome::Success)
}
