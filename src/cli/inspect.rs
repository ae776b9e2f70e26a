//! `sdvsearch inspect LOG` and `sdvsearch stats DIR`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use rayon::prelude::*;

use super::Outcome;
use crate::inspect::{find_logs, split_stats, summarize, LogSummary};
use crate::labels::Attribute;
use crate::log::read::{read_log_detailed, ReadOptions};

#[derive(Args, Debug)]
pub struct InspectArgs {
    /// The log (MCAP file).
    log: PathBuf,
    #[command(flatten)]
    sources: super::sources::SourceArgs,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
pub struct StatsArgs {
    /// A directory of logs (searched recursively).
    dir: PathBuf,
    /// Print the statistics as JSON.
    #[arg(long)]
    json: bool,
}

fn mb(bytes: u64) -> String {
    format!("{:.1} MB", bytes as f64 / 1e6)
}

pub fn run_inspect(args: InspectArgs) -> Result<Outcome> {
    let options = args.sources.read_options();
    let read = read_log_detailed(&args.log, &options)?;
    let s = summarize(&args.log, &read);
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&s)?)?;
        return Ok(Outcome::Success);
    }
    print_summary(&s)?;
    Ok(Outcome::Success)
}

fn print_summary(s: &LogSummary) -> std::io::Result<()> {
    let m = &s.meta;
    outln!("log       {}", if m.log_id.is_empty() { "(no id)" } else { &m.log_id })?;
    outln!("file      {} ({})", s.path.display(), mb(s.file_size))?;
    if !m.simulator.is_empty() {
        outln!("source    {} {}, network {}, seed {}", m.simulator, m.simulator_version, m.network, m.seed)?;
    }
    if !m.split.is_empty() {
        outln!("split     {}", m.split)?;
    }
    outln!("duration  {:.1} s from {} ns", m.duration as f64 * 1e-9, m.start_time)?;
    outln!("topics")?;
    for t in &s.topics {
        let rate = t.rate_hz.map_or("-".to_string(), |r| format!("{r:.1} Hz"));
        outln!(
            "  {:<22} {:<30} {:>6} msgs  {:>9}  {:>10}",
            t.topic,
            t.schema,
            t.messages,
            rate,
            mb(t.bytes)
        )?;
    }
    match &s.lidar_topic {
        Some(topic) => outln!(
            "lidar     {topic}: {} sweeps, {:.0} points per sweep, intensity {}",
            s.sweeps,
            s.mean_points_per_sweep,
            if s.has_intensity { "yes" } else { "no" }
        )?,
        None => outln!("lidar     none")?,
    }
    let frame = |f: &Option<String>| f.clone().unwrap_or_else(|| "?".into());
    outln!(
        "poses     {} ({} in {}, LiDAR in {})",
        s.ego_poses,
        frame(&s.frames[1]),
        frame(&s.frames[0]),
        frame(&s.frames[2])
    )?;
    if let Some(note) = &s.pose_note {
        outln!("          {note}")?;
    }
    if s.dropped_sweeps > 0 {
        outln!(
            "          {} sweeps left out: no transform from their frame to the LiDAR's",
            s.dropped_sweeps
        )?;
    }
    match &s.map {
        Some(map) => {
            let arms: Vec<String> =
                map.intersections_by_arms.iter().map(|(a, n)| format!("{n} {a}-way")).collect();
            outln!(
                "map       {} lane segments ({} in intersections), intersections: {} ({} signalised)",
                map.lane_segments,
                map.intersection_lanes,
                if arms.is_empty() { "none".to_string() } else { arms.join(", ") },
                map.traffic_light_intersections
            )?;
            // A layer the map's source lacks is "absent", never a count of 0.
            let count = |n: usize, layer: &str, what: &str| {
                if map.absent_layers.iter().any(|l| l == layer) {
                    format!("{what} absent")
                } else {
                    format!("{n} {what}")
                }
            };
            outln!(
                "          {} crossings, {} drivable areas, {}, {}, {}, {}",
                map.pedestrian_crossings,
                map.drivable_areas,
                count(map.sidewalks, "sidewalks", "sidewalks"),
                count(map.traffic_lights, "traffic_lights", "traffic lights"),
                count(map.stop_lines, "stop_lines", "stop lines"),
                count(map.buildings, "buildings", "buildings")
            )?;
            if !map.absent_layers.is_empty() {
                outln!("          absent from the source: {}", map.absent_layers.join(", "))?;
            }
        }
        None => outln!("map       none")?,
    }
    let tracks: Vec<String> = s.tracks.iter().map(|(c, n)| format!("{n} {c}")).collect();
    outln!("tracks    {}", if tracks.is_empty() { "none".to_string() } else { tracks.join(", ") })?;
    outln!("tags      {} frames", s.tag_frames)?;
    if s.tag_frames > 0 {
        outln!("  {:<22} {:>14} {:>14}", "attribute", "frames with +", "actor-frames +")?;
        for a in Attribute::ALL {
            let f = s.positive_frames.get(a.name()).copied().unwrap_or(0);
            let af = s.positive_actor_frames.get(a.name()).copied().unwrap_or(0);
            outln!("  {:<22} {:>14} {:>14}", a.name(), f, af)?;
        }
    }
    if !s.unknown_tags.is_empty() {
        outln!("unknown tags: {}", s.unknown_tags.iter().cloned().collect::<Vec<_>>().join(", "))?;
    }
    Ok(())
}

pub fn run_stats(args: StatsArgs) -> Result<Outcome> {
    let logs = find_logs(&args.dir).with_context(|| format!("{}: cannot list", args.dir.display()))?;
    if logs.is_empty() {
        anyhow::bail!("{}: no .mcap logs found", args.dir.display());
    }
    let results: Vec<_> = logs
        .par_iter()
        .map(|p| read_log_detailed(p, &ReadOptions::without_lidar()).map(|r| summarize(p, &r)))
        .collect();
    let mut summaries = Vec::new();
    let mut failed = 0;
    for r in results {
        match r {
            Ok(s) => summaries.push(s),
            Err(e) => {
                eprintln!("skipped: {e}");
                failed += 1;
            }
        }
    }
    let splits = split_stats(&summaries);
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&splits)?)?;
    } else {
        outln!("{} logs in {} ({} unreadable)", summaries.len(), args.dir.display(), failed)?;
        let names: Vec<&String> = splits.keys().collect();
        out!("{:<22}", "")?;
        for n in &names {
            out!(" {n:>10}")?;
        }
        outln!()?;
        let row = |label: &str, f: &dyn Fn(&crate::inspect::SplitStats) -> String| {
            out!("{label:<22}")?;
            for n in &names {
                out!(" {:>10}", f(&splits[*n]))?;
            }
            outln!()
        };
        row("logs", &|s| s.logs.to_string())?;
        row("hours", &|s| format!("{:.2}", s.seconds / 3600.0))?;
        row("frames", &|s| s.tag_frames.to_string())?;
        row("networks", &|s| s.networks.len().to_string())?;
        for (class, label) in [("vehicle", "vehicle tracks"), ("pedestrian", "pedestrian tracks")] {
            row(label, &|s| s.tracks.get(class).copied().unwrap_or(0).to_string())?;
        }
        outln!("positive rate (frames with at least one positive)")?;
        for a in Attribute::ALL {
            row(a.name(), &|s| format!("{:.1}%", 100.0 * s.positive_rate(*a)))?;
        }
        for (split, s) in &splits {
            outln!("{split} networks: {}", s.networks.iter().cloned().collect::<Vec<_>>().join(", "))?;
        }
    }
    Ok(if failed > 0 { Outcome::PartialFailure } else { Outcome::Success })
}
