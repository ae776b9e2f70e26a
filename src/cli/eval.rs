//! `sdvsearch eval`: the learned tagger's scene-tagging quality on a held-out split, as
//! markdown (what `docs/RESULTS.md` is made of).

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use super::Outcome;
use crate::eval::{
    evaluate, misses, region_table, rows_table, training_medians, EdgeBand, Table, NEAR_EDGE_M,
    TABLE_ATTRIBUTES,
};
use crate::index::build::find_logs;
use crate::labels::Region;
use crate::labels::{Attribute, AttributeKind};
use crate::model::Checkpoint;
use crate::tagger::{LearnedTagger, MapTags};

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// The held-out logs (directories or files).
    #[arg(long, num_args = 1.., value_name = "DIR", required = true)]
    logs: Vec<PathBuf>,
    /// The model to evaluate (default: the built-in checkpoint).
    #[arg(long, value_name = "CKPT")]
    checkpoint: Option<PathBuf>,
    /// Training logs, for the dataset-statistics baseline (their median); without them the
    /// baseline row is left out.
    #[arg(long, num_args = 1.., value_name = "DIR")]
    train_logs: Vec<PathBuf>,
    /// More models for the input ablation, as LABEL=CKPT (e.g. `map=ckpt/map-only`).
    #[arg(long, value_name = "LABEL=CKPT")]
    ablation: Vec<String>,
    /// The checkpoint the default one continued from (continual learning: the old
    /// attributes must not change).
    #[arg(long, value_name = "CKPT")]
    base: Option<PathBuf>,
    /// A model trained from scratch on the continual-learning attributes alone.
    #[arg(long, value_name = "CKPT")]
    separate: Option<PathBuf>,
    /// Where every model's `three_way` / `four_way` come from: `rule` (the log's HD map,
    /// as `index build` takes them by default) or `learned` (the network's values).
    #[arg(long, value_enum, default_value_t = MapTags::Rule, value_name = "FROM")]
    map_tags: MapTags,
    /// Evaluate every N-th frame (with a full sweep history).
    #[arg(long, default_value_t = 5)]
    frame_stride: usize,
    #[command(flatten)]
    truth: super::GroundTruthArgs,
    #[command(flatten)]
    sources: super::sources::SourceArgs,
    /// Write the markdown report here (default: print it).
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(args: EvalArgs) -> Result<Outcome> {
    let command = std::iter::once("sdvsearch".to_string())
        .chain(std::env::args().skip(1))
        .collect::<Vec<_>>()
        .join(" ");
    let tagger = |c: Checkpoint| LearnedTagger::new(c).with_map_tags(args.map_tags);
    let main = tagger(Checkpoint::load_or_default(args.checkpoint.as_deref())?);
    let mut models: Vec<(String, LearnedTagger)> = vec![("model".into(), main)];
    for spec in &args.ablation {
        let Some((label, path)) = spec.split_once('=') else {
            bail!("--ablation {spec}: expected LABEL=CKPT")
        };
        models.push((label.to_string(), tagger(Checkpoint::load(path.as_ref())?)));
    }
    if let Some(p) = &args.base {
        models.push(("base".into(), tagger(Checkpoint::load(p)?)));
    }
    if let Some(p) = &args.separate {
        models.push(("separate".into(), tagger(Checkpoint::load(p)?)));
    }
    let raster = models[0].1.checkpoint.net.raster.clone();
    for (label, m) in &models {
        if m.checkpoint.net.raster != raster {
            bail!("model {label} rasterizes differently from the main model");
        }
    }
    let mut logs = Vec::new();
    for d in &args.logs {
        logs.extend(find_logs(d)?);
    }
    let mut train = Vec::new();
    for d in &args.train_logs {
        train.extend(find_logs(d)?);
    }
    let medians = if train.is_empty() {
        Default::default()
    } else {
        training_medians(&train, &raster, args.frame_stride, args.truth.min_lidar_points)?
    };
    let bar = ProgressBar::new(logs.len() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} evaluating [{bar:30}] {pos}/{len} logs  {elapsed_precise} (eta {eta})",
        )?
        .progress_chars("=> "),
    );
    let refs: Vec<(String, &LearnedTagger)> = models.iter().map(|(l, m)| (l.clone(), m)).collect();
    let t0 = std::time::Instant::now();
    let ev = evaluate(
        &logs,
        &args.sources.read_options(),
        &refs,
        &medians,
        args.frame_stride,
        args.truth.min_lidar_points,
        &|_| bar.inc(1),
    )?;
    bar.finish_and_clear();
    for (p, why) in &ev.skipped {
        eprintln!("{}", super::skipped_line(p, why));
    }
    if ev.logs == 0 {
        bail!("no log could be evaluated");
    }
    let main_ckpt = &models[0].1.checkpoint;
    let table = |label: &str| -> &Table { &ev.models[label] };
    let mut md = String::new();
    writeln!(md, "# Tagging quality of the learned tagger\n")?;
    writeln!(md, "Produced by:\n\n```\n{}\n```\n", command)?;
    writeln!(
        md,
        "{} held-out logs ({} networks: {}), {} timesteps (every {} frame{} with a full {}-sweep history), in {:.0} s.\n",
        ev.logs,
        ev.networks.len(),
        ev.networks.join(", "),
        ev.frames,
        args.frame_stride,
        if args.frame_stride == 1 { "" } else { "s" },
        raster.sweeps,
        t0.elapsed().as_secs_f64()
    )?;
    let share = |k: usize| 100.0 * ev.actors_in_truth[k] / ev.actors_in_tracks[k].max(1e-9);
    writeln!(
        md,
        "Ground truth: {} (`--min-lidar-points {}`): {:.1} % of the vehicles and {:.1} % of the pedestrians \
         of the tracks on the tag grid, summed over the timesteps (docs/ATTRIBUTES.md, \"Observed actors\").\n",
        crate::labels::observed::describe(args.truth.min_lidar_points),
        args.truth.min_lidar_points,
        share(0),
        share(1)
    )?;
    writeln!(
        md,
        "Model: `{}`, trained by:\n\n```\n{}\n```\n\n({} steps, {} frames of {} logs, {:.0} s; seed {}).\n",
        main_ckpt.describe(),
        main_ckpt.meta.training.command,
        main_ckpt.meta.training.steps,
        main_ckpt.meta.training.frames,
        main_ckpt.meta.training.logs,
        main_ckpt.meta.training.seconds,
        main_ckpt.meta.training.seed
    )?;
    match &main_ckpt.net.calibration {
        Some(c) => {
            writeln!(
                md,
                "Decision thresholds of the discrete tags chosen on {} calibration logs ({} timesteps; neither \
                 training nor test) by:\n\n```\n{}\n```\n",
                c.logs, c.frames, c.command
            )?;
            writeln!(
                md,
                "| attribute | threshold | calibration F1 at 0.5 | at the threshold | every decision positive | positive at the threshold | truly positive |\n|---|---:|---:|---:|---:|---:|---:|"
            )?;
            let mut no_skill = Vec::new();
            for (a, t) in &c.attributes {
                if t.no_skill() {
                    no_skill.push(format!("`{}`", a.name()));
                }
                writeln!(
                    md,
                    "| {} | {:.3} | {:.1} | {:.1} | {:.1} | {:.1} % | {:.1} % |",
                    a.name(),
                    t.threshold,
                    t.f1_before,
                    t.f1_after,
                    t.f1_always_positive(),
                    t.positive_pct,
                    t.truth_pct
                )?;
            }
            writeln!(
                md,
                "\nPercentages are of the calibration decisions (timesteps x regions). \"Every decision positive\" is \
                 the F1 of calling every one positive, which a threshold below every pooled score reaches."
            )?;
            if !no_skill.is_empty() {
                writeln!(
                    md,
                    "For {} the chosen threshold is no better than that (within 1 point): on these logs the model \
                     found no threshold that tells the tag's timesteps apart, and the threshold that maximizes F1 \
                     marks nearly every timestep positive.",
                    no_skill.join(", ")
                )?;
            }
            writeln!(md)?;
        }
        None => writeln!(md, "Not calibrated: discrete tags are decided at a probability of 0.5.\n")?,
    }
    writeln!(
        md,
        "F1 (percent) for discrete tags: a timestep is positive in a region when the pooled (calibrated) score is \
         at least 0.5 (max-pooled; vehicle tags only where the tagger's own vehicle density puts a vehicle). L1 for densities \
         (sum-pooled count of actors) and speed (m/s, the max-pooled speed, over timesteps where the ground truth \
         has at least half a vehicle in the region). Ground truth: the track tagger on the logs' ground-truth tracks, \
         of the actors above.\n"
    )?;
    writeln!(md, "## Scene tagging, by region\n")?;
    writeln!(md, "{}", region_table(table("model"), &TABLE_ATTRIBUTES))?;
    if !train.is_empty() {
        writeln!(
            md,
            "The dataset-statistics baseline in the same regions (always positive; the training split's median):\n"
        )?;
        writeln!(md, "{}", region_table(&ev.statistics, &TABLE_ATTRIBUTES))?;
    }
    writeln!(md, "## Against the paper and the dataset statistics (region `full`)\n")?;
    let mut rows: Vec<(&str, &Table)> = Vec::new();
    if !train.is_empty() {
        rows.push(("dataset statistics", &ev.statistics));
    }
    rows.push(("model", table("model")));
    writeln!(md, "{}", rows_table(&rows, &TABLE_ATTRIBUTES, Region::Full, true))?;
    let missed = misses(table("model"));
    if missed.is_empty() {
        writeln!(md, "Every attribute meets the paper's Full row.\n")?;
    } else {
        writeln!(md, "Missed targets (region `full`):\n")?;
        for (a, ours, target) in missed {
            writeln!(md, "- `{}`: {ours:.2} against {target:.2}", a.name())?;
        }
        writeln!(md)?;
    }
    writeln!(md, "## Vehicles by distance from the SDV (region `full`)\n")?;
    writeln!(
        md,
        "Mean vehicles per timestep (the sum-pooled `vehicle_density` of `full`, split by the distance of each \
         cell's centre from the SDV): an L1 that is small over the scene can hide counts that are right in \
         total and wrong in place.\n"
    )?;
    writeln!(
        md,
        "| distance | ground truth | model | model - truth | model / truth |\n|---|---:|---:|---:|---:|"
    )?;
    let per_frame = |x: f64| x / ev.frames.max(1) as f64;
    let model_bands = ev.vehicles_by_range.get("model").copied().unwrap_or_default();
    for (b, w) in crate::eval::RANGE_BANDS_M.windows(2).enumerate() {
        let band = if w[1].is_finite() {
            format!("{:.0}-{:.0} m", w[0], w[1])
        } else {
            format!("{:.0} m and more", w[0])
        };
        let (t, m) = (per_frame(ev.truth_vehicles_by_range[b]), per_frame(model_bands[b]));
        writeln!(md, "| {band} | {t:.2} | {m:.2} | {:+.2} | {} |", m - t, ratio(m, t))?;
    }
    let (t, m) = (per_frame(ev.truth_vehicles_by_range.iter().sum()), per_frame(model_bands.iter().sum()));
    writeln!(md, "| all | {t:.2} | {m:.2} | {:+.2} | {} |", m - t, ratio(m, t))?;
    writeln!(md)?;
    if let Some(bands) = ev.speed_by_truth.get("model") {
        writeln!(md, "## Speed by the true speed (region `full`)\n")?;
        writeln!(
            md,
            "The max-pooled speed of `full` at the timesteps where speed is scored, split by the ground \
             truth's value (the fastest vehicle's speed, m/s). Where the error is, by the bias in each band: \
             positive where every vehicle is slow is a maximum over many vehicles' noisy readings landing high; \
             negative where one is fast is a model shrinking fast vehicles towards the typical speed.\n"
        )?;
        writeln!(
            md,
            "| true speed | timesteps | ground truth | model | model - truth | L1 |\n|---|---:|---:|---:|---:|---:|"
        )?;
        for (b, w) in crate::eval::SPEED_BANDS_MPS.windows(2).enumerate() {
            let s = &bands[b];
            let range = if w[1].is_finite() {
                format!("{:.0}-{:.0} m/s", w[0], w[1])
            } else {
                format!("{:.0} m/s and more", w[0])
            };
            if s.n == 0 {
                writeln!(md, "| {range} | 0 | - | - | - | - |")?;
                continue;
            }
            let n = s.n as f64;
            let (t, m) = (s.truth_sum / n, s.model_sum / n);
            writeln!(md, "| {range} | {} | {t:.2} | {m:.2} | {:+.2} | {:.2} |", s.n, m - t, s.l1_sum / n)?;
        }
        writeln!(md)?;
    }
    if let Some(bands) = ev.map_tags_by_edge.get("model") {
        writeln!(md, "## Map tags by where the intersections lie (region `full`)\n")?;
        writeln!(
            md,
            "The map tags count an intersection's arms, and the network sees the map on its grid only. The \
             scored timesteps split by the intersection that comes closest to the grid's edge: every \
             intersection on the grid {near:.0} m or more inside it, one closer, one reaching past it (its arms \
             there out of view). F1 in `full`, with the false positives and false negatives.\n",
            near = NEAR_EDGE_M
        )?;
        writeln!(
            md,
            "| intersections on the grid | timesteps | three_way F1 | false pos. / neg. | four_way F1 | false pos. / neg. |\n|---|---:|---:|---:|---:|---:|"
        )?;
        for band in EdgeBand::ALL {
            let what = match band {
                EdgeBand::NoIntersection => "none",
                EdgeBand::Inside => "all inside",
                EdgeBand::NearEdge => "one near the edge",
                EdgeBand::Cut => "one cut by the edge",
            };
            write!(md, "| {what} | {} |", ev.frames_by_edge[band.index()])?;
            for s in &bands[band.index()] {
                let f1 = s.value(AttributeKind::Discrete).map_or("-".to_string(), |v| format!("{v:.1}"));
                write!(md, " {f1} | {} / {} |", s.fp, s.fn_)?;
            }
            writeln!(md)?;
        }
        writeln!(md)?;
    }
    writeln!(md, "## How often each tag is on (region `full`)\n")?;
    writeln!(
        md,
        "Percent of the timesteps on which the model and the ground truth call each discrete tag positive in \
         `full`, beside the model's F1 and the F1 of calling every timestep positive: a tag that is on at nearly \
         every timestep scores that F1 however little it knows, and finds every log in a search. The last \
         column counts the logs where the ground truth has the tag at all: an F1 that rests on one or two \
         logs is one or two scenes' worth of evidence.\n"
    )?;
    writeln!(
        md,
        "| attribute | ground truth | model | model F1 | F1 of every timestep positive (the statistics row) | logs with it |\n|---|---:|---:|---:|---:|---:|"
    )?;
    let mut always_on = Vec::new();
    for &a in main_ckpt.net.attributes().iter().filter(|a| a.kind() == AttributeKind::Discrete) {
        let Some(s) = table("model").get(&(a, Region::Full)) else { continue };
        let (Some((model, truth)), Some(f1)) = (s.positive_pcts(), s.value(a.kind())) else { continue };
        let all_on = ev.statistics.get(&(a, Region::Full)).and_then(|s| s.value(a.kind())).unwrap_or(0.0);
        writeln!(
            md,
            "| {} | {truth:.1} % | {model:.1} % | {f1:.0} | {all_on:.0} | {} of {} |",
            a.name(),
            s.truth_logs,
            s.logs
        )?;
        if model >= 99.0 && truth < 99.0 {
            always_on.push(format!("`{}`", a.name()));
        }
    }
    if !always_on.is_empty() {
        writeln!(md, "\nOn at 99 % of the timesteps or more: {}.", always_on.join(", "))?;
    }
    writeln!(md)?;
    writeln!(md, "## How often each vehicle tag is on at intersections and crosswalks\n")?;
    writeln!(
        md,
        "The same for the regions `intersection` and `crosswalk` (a timestep without such a region in \
         view is negative for both): ground truth / model percent positive, then the model's F1 / the F1 of every timestep \
         positive. A model far under the ground truth's share misses the tag there; one near it and \
         still under the statistics row calls it at the wrong timesteps.\n"
    )?;
    writeln!(
        md,
        "| attribute | intersection: truth / model | F1 / all on | crosswalk: truth / model | F1 / all on |"
    )?;
    writeln!(md, "|---|---:|---:|---:|---:|")?;
    for &a in main_ckpt.net.attributes().iter().filter(|a| {
        a.kind() == AttributeKind::Discrete
            && crate::labels::rule(**a) == crate::labels::Rule::MaxWhereVehicle
    }) {
        let mut row = format!("| {} |", a.name());
        for r in [Region::Intersection, Region::Crosswalk] {
            let s = table("model").get(&(a, r));
            match s.and_then(|s| Some((s.positive_pcts()?, s.value(a.kind())?))) {
                Some(((model, truth), f1)) => {
                    let all_on = ev.statistics.get(&(a, r)).and_then(|s| s.value(a.kind())).unwrap_or(0.0);
                    write!(row, " {truth:.1} % / {model:.1} % | {f1:.0} / {all_on:.0} |")?;
                }
                None => row.push_str(" - | - |"),
            }
        }
        writeln!(md, "{row}")?;
    }
    writeln!(md)?;
    if !args.ablation.is_empty() {
        writeln!(md, "## Input ablation (region `full`)\n")?;
        let mut rows: Vec<(&str, &Table)> = Vec::new();
        if !train.is_empty() {
            rows.push(("no input (dataset statistics)", &ev.statistics));
        }
        for spec in &args.ablation {
            let label = spec.split_once('=').map_or(spec.as_str(), |(l, _)| l);
            rows.push((label, table(label)));
        }
        let main_label = format!("{} (the model)", models[0].1.checkpoint.net.config.inputs_name());
        rows.push((&main_label, table("model")));
        writeln!(md, "{}", rows_table(&rows, &TABLE_ATTRIBUTES, Region::Full, false))?;
        for spec in &args.ablation {
            let label = spec.split_once('=').map_or(spec.as_str(), |(l, _)| l);
            let m = &models.iter().find(|(l, _)| l == label).expect("loaded").1.checkpoint;
            writeln!(
                md,
                "- `{label}`: `{}`, {} steps, {:.0} s, {}",
                m.describe(),
                m.meta.training.steps,
                m.meta.training.seconds,
                if m.net.calibration.is_some() { "calibrated like the model" } else { "not calibrated" }
            )?;
        }
        writeln!(md)?;
    }
    let new: Vec<Attribute> = Attribute::ALL.iter().copied().filter(|a| !a.is_original()).collect();
    if main_ckpt.net.attributes().iter().any(|a| new.contains(a)) {
        writeln!(md, "## Continual learning (region `full` and mean over regions)\n")?;
        let mut rows: Vec<(&str, &Table)> =
            vec![("continual (frozen backbone, new rows of A)", table("model"))];
        if args.separate.is_some() {
            rows.push(("separate model on the new attributes alone", table("separate")));
        }
        writeln!(md, "{}", rows_table(&rows, &new, Region::Full, false))?;
        if args.separate.is_some() {
            writeln!(
                md,
                "| mean F1 over the 6 regions | continual | separate | gain |\n|---|---:|---:|---:|"
            )?;
            for &a in &new {
                let mean = |t: &Table| {
                    let v: Vec<f64> =
                        Region::ALL.iter().filter_map(|&r| t.get(&(a, r))?.value(a.kind())).collect();
                    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
                };
                let (c, s) = (mean(table("model")), mean(table("separate")));
                let f = |x: Option<f64>| x.map_or("-".into(), |x| format!("{x:.1}"));
                let gain = match (c, s) {
                    (Some(c), Some(s)) if s > 0.0 => format!("{:+.0} %", 100.0 * (c - s) / s),
                    _ => "-".into(),
                };
                writeln!(md, "| {} | {} | {} | {gain} |", a.name(), f(c), f(s))?;
            }
            writeln!(md)?;
        }
        if args.base.is_some() {
            let (b, m) = (table("base"), table("model"));
            let mut worst: f64 = 0.0;
            for &a in &TABLE_ATTRIBUTES {
                for &r in Region::ALL {
                    if let (Some(x), Some(y)) = (
                        b.get(&(a, r)).and_then(|s| s.value(a.kind())),
                        m.get(&(a, r)).and_then(|s| s.value(a.kind())),
                    ) {
                        worst = worst.max((x - y).abs());
                    }
                }
            }
            writeln!(
                md,
                "Old attributes after adding the new ones: the largest change of any table-1 score in any region is \
                 {worst:.3} (the backbone and the old rows of A are frozen, so E and their V are unchanged).\n"
            )?;
        }
    }
    match &args.out {
        Some(p) => {
            std::fs::write(p, &md)?;
            eprintln!("wrote {}", p.display());
        }
        None => out!("{md}")?,
    }
    // Like every batch command: exit code 2 when a log was skipped (reported above).
    Ok(if ev.skipped.is_empty() { Outcome::Success } else { Outcome::PartialFailure })
}

/// `model / truth` as a percentage of the truth, `-` where the truth is 0.
fn ratio(model: f64, truth: f64) -> String {
    if truth > 0.0 {
        format!("{:.0} %", 100.0 * model / truth)
    } else {
        "-".into()
    }
}
