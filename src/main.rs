//! The `opgp` command line: parse, load config, call the library.

mod cli;

use clap::{Parser, Subcommand};

/// OPGP: occupancy prediction-guided neural planning on the Waymo Open Motion Dataset.
#[derive(Parser, Debug)]
#[command(name = "opgp", version, about, long_about = None, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Evaluate OPGP: Table I and Table II over a dataset (sharded, mergeable).
    Eval(cli::eval::EvalArgs),
    /// Train the stage-1 network on a sample cache.
    Train(cli::train::TrainArgs),
    /// Write realistic synthetic scenarios in the exact WOMD TFRecord format.
    Synth(cli::synth::SynthArgs),
    /// Turn scenarios into compact sample cache shards for training and evaluation.
    Preprocess(cli::preprocess::PreprocessArgs),
    /// Summarise the scenarios in WOMD TFRecord files.
    Inspect(cli::inspect::InspectArgs),
    /// Rasterise one scenario and dump its grids (Waymo-exact occupancy, flow, road graph).
    Features(cli::features::FeaturesArgs),
    /// Draw one scenario (map, agents, history, future occupancy, route) as a PNG.
    Render(cli::render::RenderArgs),
    /// Plan one scene and draw its occupancy, network plans, refined plan and logged future.
    Plan(cli::plan::PlanArgs),
    /// Score raw occupancy grids with Waymo's PR-AUC and soft-IoU.
    ScoreOccupancy(cli::score_occupancy::ScoreOccupancyArgs),
    /// Merge partial results of sharded eval runs.
    Merge(cli::merge::MergeArgs),
    /// Measure throughput (e.g. `opgp bench refine --batch 1024 --iters 50`).
    Bench(cli::bench::BenchArgs),
    /// Show GPU adapters, the chosen device and backends.
    Info(cli::info::InfoArgs),
}

/// mimalloc: every tensor of the network is a large, short-lived allocation; glibc maps and
/// zero-fills those afresh each time (page faults were ~8 % of a CPU forward pass).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        // Mesa prints "XDG_RUNTIME_DIR is invalid" on every adapter enumeration without it.
        // SAFETY: first statement of main, before any thread exists.
        unsafe { std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir()) };
    }
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let cli = Cli::parse();
    // Ctrl-C / SIGTERM stop the long loops that save between batches (see
    // `opgp::interrupt`); every other command keeps the default (the first Ctrl-C ends it).
    let saves_between_batches = match &cli.command {
        Command::Eval(a) => !a.compare,
        Command::Train(a) => !a.validate_only,
        Command::Preprocess(_) => true,
        _ => false,
    };
    if saves_between_batches && let Err(e) = opgp::interrupt::install() {
        eprintln!("warning: Ctrl-C will not stop cleanly: {e}");
    }
    let result = match cli.command {
        Command::Inspect(a) => cli::inspect::run(a),
        Command::Info(a) => cli::info::run(a),
        Command::Bench(a) => cli::bench::run(a),
        Command::Train(a) => cli::train::run(a),
        Command::Eval(a) => cli::eval::run(a),
        Command::Merge(a) => cli::merge::run(a),
        Command::Plan(a) => cli::plan::run(a),
        Command::Synth(a) => cli::synth::run(a),
        Command::Features(a) => cli::features::run(a),
        Command::ScoreOccupancy(a) => cli::score_occupancy::run(a),
        Command::Preprocess(a) => cli::preprocess::run(a),
        Command::Render(a) => cli::render::run(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            let line = cause_line(&e);
            if let Some(stop) = opgp::interrupt::requested() {
                // The loop saved its last batch before returning: say so once, exit 128 + N.
                eprintln!("{line}; what was finished is saved: rerun the same command to resume");
                return std::process::ExitCode::from(stop.exit_status());
            }
            eprintln!("error: {line}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// One line with the whole cause chain, "what failed: why: deeper why", each cause once: an
/// error whose message already ends with its source's (`"{path}: {source}"`) would otherwise
/// print the OS error twice.
fn cause_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let m = cause.to_string();
        if m.is_empty() || line.ends_with(&m) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&m);
    }
    line
}
