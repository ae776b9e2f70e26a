//! The command line: argument parsing and printing. Each subcommand is a thin layer over
//! the library; errors come back here and are printed as one line with exit code 2.

/// `println!` that returns the write's error instead of panicking: every line of a
/// command's output on stdout goes through it, so that a closed pipe (`sdvsearch QUERY |
/// head -1`) ends the command quietly instead of panicking ([`main`]).
macro_rules! outln {
    () => {
        $crate::cli::write_stdout(format_args!("\n"))
    };
    ($($arg:tt)*) => {
        $crate::cli::write_stdout(format_args!("{}\n", format_args!($($arg)*)))
    };
}

/// `print!` that returns the write's error instead of panicking (see `outln!`).
macro_rules! out {
    ($($arg:tt)*) => {
        $crate::cli::write_stdout(format_args!($($arg)*))
    };
}

mod calibrate;
mod eval;
mod eval_queries;
mod import;
mod index;
mod inspect;
mod panics;
mod queries;
mod rasterize;
mod render;
mod search;
mod sim;
mod sources;
mod train;

use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};

/// Which actors the ground truth holds a tagger to (`train`'s targets, `eval`,
/// `calibrate`, `eval-queries`).
#[derive(Args, Debug, Clone, Copy)]
pub(crate) struct GroundTruthArgs {
    /// Only the actors with at least N LiDAR returns on them in the frame's newest sweep,
    /// what a sensor can be held to (0: every actor of the tracks, also those hidden from
    /// the SDV).
    #[arg(long, value_name = "N", default_value_t = crate::labels::observed::DEFAULT_MIN_POINTS)]
    pub min_lidar_points: usize,
}

/// Find when and where things happen in self-driving logs.
///
/// `sdvsearch "QUERY"` searches the index (see GRAMMAR.md for the language); exit code 0
/// when there are hits, 1 when there are none, 2 on an error.
#[derive(Parser, Debug)]
#[command(name = "sdvsearch", version, about, args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    search: search::SearchArgs,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Simulate a fleet: SUMO traffic, simulated LiDAR, HD map and ground-truth tags.
    Sim(sim::SimArgs),
    /// Convert logs of a public dataset (Argoverse 2) into sdvsearch logs.
    Import(import::ImportArgs),
    /// Summarise one log: topics, rates, map, actors and tags.
    Inspect(inspect::InspectArgs),
    /// Summarise a directory of logs: per-split counts and per-attribute positive rates.
    Stats(inspect::StatsArgs),
    /// List the saved scenario queries (and check that each parses).
    Queries(queries::QueriesArgs),
    /// Build, rebuild or describe the search index.
    Index(index::IndexArgs),
    /// Retrieval quality of the saved queries on a labelled split (balanced accuracy).
    EvalQueries(eval_queries::EvalQueriesArgs),
    /// A bird's-eye-view picture of one moment of a log, with tag heat maps (PNG).
    Render(render::RenderArgs),
    /// A span of a log as MCAP for Foxglove, with the tags as foxglove.Grid topics.
    Export(render::ExportArgs),
    /// Rasterize training logs once into a frames file (which `train --logs` takes).
    Rasterize(rasterize::RasterizeArgs),
    /// Train the universal embedding network (or add attributes to a trained one).
    // Boxed: its options are the most of any command.
    Train(Box<train::TrainArgs>),
    /// The learned tagger's scene-tagging quality on held-out logs (markdown).
    Eval(eval::EvalArgs),
    /// Choose the decision thresholds of a checkpoint's discrete tags, and where its
    /// vehicle tags are read, on held-out logs.
    Calibrate(calibrate::CalibrateArgs),
}

/// How a command that returned without an error ended: exit code 0, or 2 when some items
/// of a batch failed (each already reported on stderr).
pub(crate) enum Outcome {
    Success,
    /// Some items of a batch failed (each already reported); the rest succeeded.
    PartialFailure,
    /// A search found nothing (exit code 1).
    NoHits,
    /// The command failed and has already printed why (exit code 2).
    Failed,
}

pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    let result = panics::catching(move || match cli.command {
        Some(Command::Sim(args)) => sim::run(args),
        Some(Command::Import(args)) => import::run(args),
        Some(Command::Inspect(args)) => inspect::run_inspect(args),
        Some(Command::Stats(args)) => inspect::run_stats(args),
        Some(Command::Queries(args)) => queries::run(args),
        Some(Command::Index(args)) => index::run(args),
        Some(Command::EvalQueries(args)) => eval_queries::run(args),
        Some(Command::Render(args)) => render::run_render(args),
        Some(Command::Export(args)) => render::run_export(args),
        Some(Command::Rasterize(args)) => rasterize::run(args),
        Some(Command::Train(args)) => train::run(*args),
        Some(Command::Eval(args)) => eval::run(args),
        Some(Command::Calibrate(args)) => calibrate::run(args),
        None => search::run(cli.search),
    });
    match result {
        Ok(Outcome::Success) => ExitCode::SUCCESS,
        Ok(Outcome::NoHits) => ExitCode::from(1),
        Ok(Outcome::PartialFailure | Outcome::Failed) => ExitCode::from(2),
        // A reader that went away (`| head`) is not an error, as with ripgrep: stop quietly.
        Err(e) if is_broken_pipe(&e) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            ExitCode::from(2)
        }
    }
}

/// Writes to stdout (through its lock), returning errors instead of panicking as
/// `print!` does; what `outln!` and `out!` call.
pub(crate) fn write_stdout(args: std::fmt::Arguments<'_>) -> std::io::Result<()> {
    use std::io::Write;
    std::io::stdout().lock().write_fmt(args)
}

/// Whether an error comes from writing to a pipe whose reader has closed it.
fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>().is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

/// The line that reports an input a batch job skipped: its path, then why, on one line.
/// Readers' errors name their file already; the path is not repeated.
pub(crate) fn skipped_line(path: &std::path::Path, why: &str) -> String {
    let (path, why) = (path.display().to_string(), why.replace('\n', " "));
    match why.strip_prefix(&path) {
        Some(rest) if rest.starts_with(':') => format!("skipped: {path}{rest}"),
        _ => format!("skipped: {path}: {why}"),
    }
}

/// An error and its causes on one line, outermost first.
pub(crate) fn one_line(e: &anyhow::Error) -> String {
    let mut parts: Vec<String> = Vec::new();
    for cause in e.chain() {
        let s = cause.to_string();
        // Skip causes whose text the outer message already contains.
        if !parts.iter().any(|p| p.contains(&s)) {
            parts.push(s);
        }
    }
    parts.join(": ").replace('\n', " ")
}
