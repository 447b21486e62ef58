//! `opgp score-occupancy`: Waymo PR-AUC and soft IoU of raw grids.

use std::fs;
use std::path::PathBuf;

use anyhow::{Context, bail};
use opgp::metrics::occupancy::{PrAuc, SoftIou};
use serde_json::json;

/// Score raw occupancy grids with Waymo's official PR-AUC (Keras, 100 thresholds,
/// interpolated) and soft IoU.
///
/// `auc` and `soft_iou` pool all K frames into one metric, like one official call on a batch
/// of K grids; `per_frame` scores each frame alone.
#[derive(clap::Args, Debug)]
pub struct ScoreOccupancyArgs {
    /// Truth: raw u8 (0 = free, anything else = occupied for the AUC; taken as 0/1 for the
    /// IoU), K·H·W bytes, C order.
    #[arg(long, value_name = "FILE")]
    pub truth: PathBuf,
    /// Prediction: raw f32 little-endian probabilities, K·H·W values, C order.
    #[arg(long, value_name = "FILE")]
    pub pred: PathBuf,
    /// Grid shape K,H,W (e.g. 2,100,100).
    #[arg(long, value_name = "K,H,W")]
    pub shape: String,
    /// Print one JSON object (keys: auc, soft_iou, per_frame, cells, positives).
    #[arg(long)]
    pub json: bool,
}

fn parse_shape(s: &str) -> anyhow::Result<[usize; 3]> {
    let v: Vec<usize> =
        s.split(',')
            .map(|p| p.trim().parse::<usize>())
            .collect::<Result<_, _>>()
            .with_context(|| format!("--shape {s:?}: expected three positive integers K,H,W"))?;
    match v.as_slice() {
        [k, h, w] if *k > 0 && *h > 0 && *w > 0 => Ok([*k, *h, *w]),
        _ => bail!("--shape {s:?}: expected three positive integers K,H,W"),
    }
}

/// Runs the subcommand.
pub fn run(args: ScoreOccupancyArgs) -> anyhow::Result<()> {
    let [k, h, w] = parse_shape(&args.shape)?;
    let n = k * h * w;
    let truth =
        fs::read(&args.truth).with_context(|| format!("reading {}", args.truth.display()))?;
    let pred_bytes =
        fs::read(&args.pred).with_context(|| format!("reading {}", args.pred.display()))?;
    if truth.len() != n {
        bail!("{} has {} bytes, shape {} needs {n}", args.truth.display(), truth.len(), args.shape);
    }
    if pred_bytes.len() != 4 * n {
        bail!(
            "{} has {} bytes, shape {} needs {} (f32)",
            args.pred.display(),
            pred_bytes.len(),
            args.shape,
            4 * n
        );
    }
    let t: Vec<f32> = truth.iter().map(|&b| if b != 0 { 1.0 } else { 0.0 }).collect();
    let p: Vec<f32> =
        pred_bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let (mut auc, mut iou) = (PrAuc::default(), SoftIou::default());
    let mut frames = Vec::with_capacity(k);
    for f in 0..k {
        let r = f * h * w..(f + 1) * h * w;
        let (mut a, mut i) = (PrAuc::default(), SoftIou::default());
        a.add(&t[r.clone()], &p[r.clone()]);
        i.add(&t[r.clone()], &p[r]);
        frames.push(json!({ "frame": f, "auc": a.value(), "soft_iou": i.value(), "positives": a.positives() }));
        auc.merge(&a);
        iou.merge(&i);
    }
    if args.json {
        let out = json!({ "auc": auc.value(), "soft_iou": iou.value(), "cells": n, "positives": auc.positives(), "per_frame": frames });
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!(
            "auc {:.8}  soft_iou {:.8}  ({} cells, {} positive)",
            auc.value(),
            iou.value(),
            n,
            auc.positives()
        );
        for fr in &frames {
            println!(
                "  frame {}: auc {:.8} soft_iou {:.8}",
                fr["frame"],
                fr["auc"].as_f64().unwrap_or(0.0),
                fr["soft_iou"].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(())
}
