//! `opgp merge`: combine the partial results of sharded `opgp eval` runs.

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use opgp::eval::run::merge_partials;
use opgp::eval::{EvalReport, Partial};

/// Merge the partial results of `opgp eval --shard I/N` runs into the numbers of one
/// unsharded run (exactly: all sums are integers).
///
/// PARTS are part-*.json files or folders holding them. Parts must come from the same model,
/// data and configs, and each shard may appear once; a missing or unfinished shard is an
/// error unless --allow-incomplete.
#[derive(clap::Args, Debug)]
pub struct MergeArgs {
    /// Partial-result files (part-IIIII-of-NNNNN.json) or folders of them.
    #[arg(required = true, num_args = 1.., value_name = "PARTS")]
    pub parts: Vec<PathBuf>,
    /// Print the report as one JSON object instead of Markdown tables.
    #[arg(long)]
    pub json: bool,
    /// Also write the JSON report to FILE (and the Markdown tables to FILE with extension .md).
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Merge even when shards are missing or unfinished (the numbers then cover only them).
    #[arg(long)]
    pub allow_incomplete: bool,
    /// Accept parts without a single scene in total (every rate and mean `null` / `–`);
    /// without it that is an error (parts whose scenes were all skipped are reported).
    #[arg(long)]
    pub allow_empty: bool,
}

/// Part files of one argument: the file, or the folder's `part-*.json`, sorted.
fn part_files(p: &Path) -> anyhow::Result<Vec<PathBuf>> {
    if !p.is_dir() {
        return Ok(vec![p.to_path_buf()]);
    }
    let mut v: Vec<PathBuf> = fs::read_dir(p)
        .with_context(|| format!("listing {}", p.display()))?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|f| {
            f.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("part-") && n.ends_with(".json"))
        })
        .collect();
    v.sort();
    if v.is_empty() {
        bail!("{} holds no part-*.json files", p.display());
    }
    Ok(v)
}

/// Runs the subcommand.
pub fn run(args: MergeArgs) -> anyhow::Result<()> {
    // One writer of the folder --out is written into (readers of the parts are not blocked).
    let _lock = match &args.out {
        Some(out) => {
            let dir = out.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
            Some(opgp::out_lock::lock(dir, "merge")?)
        }
        None => None,
    };
    let mut parts = Vec::new();
    for a in &args.parts {
        for f in part_files(a)? {
            parts.push(Partial::read(&f).with_context(|| format!("reading {}", f.display()))?);
        }
    }
    let (merged, missing) = merge_partials(&parts)?;
    let unfinished: Vec<usize> =
        parts.iter().filter(|p| !p.complete).map(|p| p.shard.index).collect();
    if !missing.is_empty() || !unfinished.is_empty() {
        let msg = format!(
            "of {} shards, missing {:?}, unfinished {:?}",
            merged.shard.count, missing, unfinished
        );
        if !args.allow_incomplete {
            bail!("{msg} (rerun those shards, or pass --allow-incomplete)");
        }
        eprintln!("warning: {msg}: the numbers cover only the shards given");
    }
    let report = EvalReport::new(&merged.accumulator, &merged.device, &merged.stage1)
        .with_closed_loop(merged.closed_loop.as_ref())
        .with_transfers(merged.transfers.as_ref());
    let data: Vec<String> = args.parts.iter().map(|p| p.display().to_string()).collect();
    super::eval::refuse_empty(&data, report.scenes, &report.skipped, args.allow_empty)?;
    if let Some(out) = &args.out {
        opgp::atomic_file::write(out, report.to_json().as_bytes())
            .with_context(|| format!("writing {}", out.display()))?;
        let md = out.with_extension("md");
        opgp::atomic_file::write(&md, report.to_markdown().as_bytes())
            .with_context(|| format!("writing {}", md.display()))?;
    }
    eprintln!("merged {} parts: {} scenes", parts.len(), report.scenes);
    if args.json {
        println!("{}", report.to_json());
    } else {
        print!("{}", report.to_markdown());
    }
    Ok(())
}
