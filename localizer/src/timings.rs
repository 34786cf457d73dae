//! `localizer timings`: where the queries' time went, from `localizer query --report`
//! files: the median seconds of every stage over every query of the reports.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use shared::evaluation::median;

/// The stages a report times, in the order a query runs them (the networks, `net_NAME`,
/// in the order the reports list them, which is by name; `networks` their sum; `total`
/// decode to pose, printed apart).
fn stage_order(first_seen: &[String]) -> Vec<String> {
    const AFTER_NETWORKS: [&str; 7] = ["networks", "retrieval", "matching_scw", "matching_2d3d_scc", "cluster", "dcv", "ransac"];
    let nets = first_seen.iter().filter(|s| s.starts_with("net_")).cloned();
    let mut order: Vec<String> = std::iter::once("decode".to_string()).chain(nets).chain(AFTER_NETWORKS.iter().map(|s| s.to_string())).collect();
    let rest: Vec<String> = first_seen.iter().filter(|s| !order.contains(s) && s.as_str() != "total").cloned().collect();
    order.extend(rest);
    order
}

pub fn run(reports: &[PathBuf], row: Option<&str>) -> Result<()> {
    let (mut per_stage, mut seen): (BTreeMap<String, Vec<f64>>, Vec<String>) = Default::default();
    let mut queries = 0;
    for path in reports {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        let parsed: Vec<serde_json::Value> = serde_json::from_str(&text).with_context(|| format!("{} is not a `localizer query --report` file (a JSON list of query reports)", path.display()))?;
        for query in &parsed {
            let Some(timings) = query["timings_ms"].as_object() else { bail!("{}: a query report without timings_ms", path.display()) };
            queries += 1;
            for (stage, ms) in timings {
                let ms = ms.as_f64().with_context(|| format!("{}: timing {stage} is not a number", path.display()))?;
                if !seen.contains(stage) {
                    seen.push(stage.clone());
                }
                per_stage.entry(stage.clone()).or_default().push(ms / 1e3);
            }
        }
    }
    if queries == 0 {
        bail!("the reports hold no queries");
    }
    let seconds = |stage: &str| median(per_stage.get(stage).cloned().unwrap_or_default());
    let stages: Vec<String> = stage_order(&seen).into_iter().filter(|s| per_stage.contains_key(s)).map(|s| format!("{s} {:.2}", seconds(&s))).collect();
    match row {
        Some(name) => println!("| {name} | {queries} | {:.2} | {} |", seconds("total"), stages.join(", ")),
        None => {
            println!("{queries} queries, median seconds: total {:.2}", seconds("total"));
            for s in stages {
                println!("  {s}");
            }
        }
    }
    Ok(())
}
