//! `change-audit`: a `mapper changes` report on the synthetic street judged by the
//! scene's ground truth. For every facade of the side rows (the buildings of
//! `scene.json`), the old map's points on it that the report asked about, the fraction
//! vanished, how many lie in changed areas, and whether the facade was reported changed
//! (at least half of its asked points in changed areas) against `changes.json` of the
//! later survey. A facade with fewer than `min_points` asked points is not judged.
//!
//!   change-audit --map OLD.db --changes changes.json --scene SURVEY2_DIR

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use shared::bundle::MapBundle;

/// A point lies on a facade when within this distance of its plane (metres), inside its
/// extent along the street and above the pavement.
const ON_FACADE_M: f64 = 0.5;

fn read_json(path: &std::path::Path) -> Result<serde_json::Value> {
    serde_json::from_slice(&std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?).with_context(|| format!("{} is not JSON", path.display()))
}

fn ids(v: &serde_json::Value) -> Vec<usize> {
    v.as_array().map(|a| a.iter().filter_map(|x| x.as_u64().map(|x| x as usize)).collect()).unwrap_or_default()
}

fn main() -> Result<()> {
    let mut it = std::env::args().skip(1);
    let (mut map, mut changes, mut scene) = (None, None, None);
    while let Some(flag) = it.next() {
        let value = it.next().with_context(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--map" => map = Some(PathBuf::from(value)),
            "--changes" => changes = Some(PathBuf::from(value)),
            "--scene" => scene = Some(PathBuf::from(value)),
            _ => bail!("unknown flag {flag}; usage: change-audit --map OLD.db --changes changes.json --scene SURVEY2_DIR"),
        }
    }
    let (Some(map), Some(changes), Some(scene)) = (map, changes, scene) else { bail!("usage: change-audit --map OLD.db --changes changes.json --scene SURVEY2_DIR") };
    let bundle = MapBundle::open(&map)?;
    let report = read_json(&changes)?;
    let scene_json = read_json(&scene.join("scene.json"))?;
    let truth = read_json(&scene.join("changes.json"))?;
    let changed: BTreeSet<u64> = truth["changes"].as_array().into_iter().flatten().filter_map(|c| c["building"].as_u64()).collect();
    let min_points = report["settings"]["min_points"].as_u64().unwrap_or(10) as usize;

    let vanished: BTreeSet<usize> = ids(&report["point_ids"]["vanished"]).into_iter().collect();
    let asked: Vec<usize> = vanished.iter().copied().chain(ids(&report["point_ids"]["kept"])).collect();
    let in_areas: BTreeSet<usize> = report["areas"].as_array().into_iter().flatten().flat_map(|a| ids(&a["point_ids"])).collect();

    // Facade of each asked point.
    let buildings = scene_json["buildings"].as_array().context("scene.json has no buildings")?;
    let facade_of = |p: usize| -> Option<usize> {
        let x = bundle.points.get(p)?.xyz;
        buildings.iter().position(|b| {
            let (min, max) = (&b["min"], &b["max"]);
            let f = |v: &serde_json::Value, k: usize| v[k].as_f64().unwrap_or(f64::NAN);
            let plane = match b["front"].as_str() {
                Some("NegY") => f(min, 1),
                Some("PosY") => f(max, 1),
                _ => return false,
            };
            x.x >= f(min, 0) && x.x <= f(max, 0) && (x.y - plane).abs() <= ON_FACADE_M && x.z > 0.2 && x.z <= f(max, 2)
        })
    };
    // building -> (asked, vanished, in areas)
    let mut per: BTreeMap<usize, (usize, usize, usize)> = BTreeMap::new();
    for &p in &asked {
        if let Some(b) = facade_of(p) {
            let e = per.entry(b).or_default();
            e.0 += 1;
            e.1 += vanished.contains(&p) as usize;
            e.2 += in_areas.contains(&p) as usize;
        }
    }
    for &b in &changed {
        per.entry(b as usize).or_default();
    }
    println!("| building | side | x range (m) | truth | asked | vanished | in changed areas | verdict |");
    println!("|---|---|---|---|---|---|---|---|");
    let (mut hits, mut misses, mut false_alarms, mut judged_unchanged, mut not_judged) = (0, 0, 0, 0, 0);
    for (&b, &(n, v, a)) in &per {
        let building = &buildings[b];
        let is_changed = changed.contains(&(b as u64));
        let side = if building["front"].as_str() == Some("NegY") { "left" } else { "right" };
        let verdict = if n < min_points {
            not_judged += is_changed as usize;
            "not judged".to_string()
        } else {
            let reported = 2 * a >= n;
            match (is_changed, reported) {
                (true, true) => hits += 1,
                (true, false) => misses += 1,
                (false, true) => false_alarms += 1,
                (false, false) => {}
            }
            judged_unchanged += !is_changed as usize;
            if reported { "reported changed" } else { "not reported" }.to_string()
        };
        let pct = if n > 0 { format!("{:.0} %", 100.0 * v as f64 / n as f64) } else { "-".into() };
        println!(
            "| {b} | {side} | {:.1}..{:.1} | {} | {n} | {pct} | {a} | {verdict} |",
            building["min"][0].as_f64().unwrap_or(f64::NAN),
            building["max"][0].as_f64().unwrap_or(f64::NAN),
            if is_changed { "repainted" } else { "unchanged" }
        );
    }
    let areas = report["areas"].as_array().map_or(0, Vec::len);
    println!(
        "changed facades reported: {hits} of {} ({misses} missed, {not_judged} not judged); unchanged facades reported: {false_alarms} of {judged_unchanged} judged; {areas} changed areas",
        changed.len()
    );
    Ok(())
}
