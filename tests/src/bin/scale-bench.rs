//! `scale-bench`: the pieces of `scripts/scale_bench.sh`, which measures how opening a
//! map and querying it grow with the map.
//!
//! - `scale-bench tile --map SRC --images N --out OUT`: a bundle of at least N images made
//!   of copies ("tiles") of the real bundle SRC, laid side by side on a grid: every row is
//!   a real row of SRC (keypoints, descriptors, labels, points, observations), with ids,
//!   names, poses and point positions moved per tile. Each tile's global descriptors are
//!   SRC's with their components permuted and sign-flipped by a per-tile key: within a
//!   tile they relate as SRC's do, across tiles they are unrelated, as other streets'
//!   would be. The result is labelled in its metadata (`tiled_from`). It is a synthetic
//!   district of real-sized rows, not a real district.
//! - `scale-bench open --map MAP`: opens MAP as the localizer does (`--retrieval auto`)
//!   and prints the time, the process's resident memory and whether it holds the
//!   retrieval codes, as JSON.
//! - `scale-bench retrieval --images N --dim D`: what brute-force retrieval (the
//!   localizer's `top_k_cosine`) over N random unit descriptors of dimension D costs,
//!   with the matrix's memory, as JSON.
//! - `scale-bench index --maps A.db,B.db,... --images N --work DIR [--methods
//!   scan-signs,graph-signs,graph-i8,graph-f16] [--shortlists 50,100,200]`: brute force
//!   against the indexes of `shared::retrieval::index` over N global descriptors: the real rows of the maps
//!   given, then keyed copies of them (as `tile` keys them) up to N. The queries are the
//!   real rows, each leaving itself out; the descriptors are read back from an SQLite
//!   table of N rows for the re-ranking, as the localizer reads them from a bundle. Per
//!   method and shortlist: build time, the index's memory, query time (median), the
//!   retrieval recall@10 (the share of the top 10 that are the query's own map's images)
//!   beside brute force's, and the share of brute force's top 10 found; as JSON lines.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rusqlite::{params, Connection};
use shared::geometry::Pose;

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("scale-bench: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let value = |flag: &str| -> Result<String> {
        let i = args.iter().position(|a| a == flag).with_context(|| format!("{flag} is required"))?;
        args.get(i + 1).cloned().with_context(|| format!("{flag} needs a value"))
    };
    let number = |flag: &str| -> Result<usize> { value(flag)?.parse().with_context(|| format!("{flag} takes a whole number")) };
    match args.first().map(String::as_str) {
        Some("tile") => tile(Path::new(&value("--map")?), number("--images")?, Path::new(&value("--out")?)),
        Some("open") => open(Path::new(&value("--map")?)),
        Some("retrieval") => retrieval(number("--images")?, number("--dim")?),
        Some("index") => {
            let list = |flag: &str, default: &str| -> Vec<String> { value(flag).unwrap_or_else(|_| default.to_string()).split(',').map(str::to_string).collect() };
            let shortlists = list("--shortlists", "50,100,200").iter().map(|v| v.parse::<usize>().with_context(|| format!("--shortlists: '{v}' is not a whole number"))).collect::<Result<Vec<_>>>()?;
            index_bench(&list("--maps", ""), number("--images")?, Path::new(&value("--work")?), &list("--methods", "scan-signs,graph-signs,graph-i8"), &shortlists)
        }
        _ => bail!("usage: scale-bench tile --map SRC --images N --out OUT | open --map MAP | retrieval --images N --dim D | index --maps A,B --images N --work DIR"),
    }
}

/// The resident and peak resident memory of this process, in MiB (from /proc).
fn memory_mib() -> (f64, f64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| status.lines().find(|l| l.starts_with(name)).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<f64>().ok()).unwrap_or(f64::NAN) / 1024.0;
    (field("VmRSS:"), field("VmHWM:"))
}

fn open(map: &Path) -> Result<()> {
    let started = Instant::now();
    let index = shared::localization::MapIndex::open(map, shared::bundle::Retrieval::AUTO)?;
    let open_s = started.elapsed().as_secs_f64();
    let (rss, peak) = memory_mib();
    let out = serde_json::json!({
        "map": map.display().to_string(),
        "images": index.catalog.images.len(),
        "global_descriptor_dim": index.catalog.global_descriptor_dim,
        "retrieval_codes": index.catalog.retrieval_codes.is_some(),
        "points3d": index.table_rows.get("points3d"),
        "observations": index.table_rows.get("observations"),
        "file_bytes": std::fs::metadata(map)?.len(),
        "open_s": open_s,
        "rss_mib_after_open": rss,
        "peak_rss_mib": peak,
    });
    println!("{out}");
    Ok(())
}

fn retrieval(images: usize, dim: usize) -> Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let unit = |rng: &mut ChaCha8Rng| {
        let v: Vec<f32> = (0..dim).map(|_| rng.random::<f32>() - 0.5).collect();
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(move |x| x / n)
    };
    let before = memory_mib().0;
    let matrix: Vec<f32> = (0..images).flat_map(|_| unit(&mut rng).collect::<Vec<_>>()).collect();
    let held = memory_mib().0 - before;
    let mut times = Vec::new();
    for _ in 0..7 {
        let query: Vec<f32> = unit(&mut rng).collect();
        let started = Instant::now();
        let top = shared::retrieval::top_k_cosine(&query, &matrix, 10);
        times.push(started.elapsed().as_secs_f64());
        assert_eq!(top.len(), 10.min(images));
    }
    times.sort_by(f64::total_cmp);
    let out = serde_json::json!({ "images": images, "dim": dim, "matrix_mib": (matrix.len() * 4) as f64 / (1 << 20) as f64, "rss_growth_mib": held, "median_query_s": times[times.len() / 2] });
    println!("{out}");
    Ok(())
}

/// A descriptor with its components permuted and sign-flipped by the generator's key:
/// copies keyed alike relate as their sources do, copies keyed apart are unrelated.
fn keyed_copy(g: &[f32], rng: &mut ChaCha8Rng) -> Vec<f32> {
    let mut order: Vec<usize> = (0..g.len()).collect();
    order.shuffle(rng);
    let signs: Vec<f32> = (0..g.len()).map(|_| if rng.random_bool(0.5) { 1.0 } else { -1.0 }).collect();
    order.iter().zip(&signs).map(|(&k, s)| g[k] * s).collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Brute force against the indexes over `images` descriptors (see the module's notes).
fn index_bench(maps: &[String], images: usize, work: &Path, methods: &[String], shortlists: &[usize]) -> Result<()> {
    use integration_tests::graph_index::{DescriptorIndex, IndexCoding, IndexSettings};
    use shared::retrieval::index::{rerank, SignCodes};
    // The real rows, each with the map it comes from: a query's relevant images are its
    // own map's others.
    let (mut real, mut scene): (Vec<Vec<f32>>, Vec<usize>) = (Vec::new(), Vec::new());
    for (k, m) in maps.iter().filter(|m| !m.is_empty()).enumerate() {
        let db = Connection::open_with_flags(m, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY).with_context(|| format!("cannot open {m}"))?;
        let rows: Vec<Vec<u8>> = db.prepare("SELECT data FROM global_descriptors ORDER BY image_id")?.query_map([], |r| r.get(0))?.collect::<rusqlite::Result<_>>()?;
        for r in rows {
            real.push(shared::blob::from_bytes::<f32>(&r).with_context(|| format!("a global descriptor of {m}"))?);
            scene.push(k);
        }
    }
    let dim = real.first().map(Vec::len).context("--maps gave no global descriptors")?;
    if real.iter().any(|g| g.len() != dim) {
        bail!("the maps' global descriptors differ in length: give maps of one extractor and codebook size");
    }
    std::fs::create_dir_all(work)?;
    let rows_path = work.join(format!("descriptors_{images}_{dim}.sqlite"));
    let mut matrix: Vec<f32> = Vec::with_capacity(images * dim);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for copy in 0..images.div_ceil(real.len()) {
        for g in &real {
            if matrix.len() < images * dim {
                matrix.extend(if copy == 0 { g.clone() } else { keyed_copy(g, &mut rng) });
            }
        }
    }
    if !rows_path.exists() {
        let tmp = rows_path.with_extension("partial");
        let _ = std::fs::remove_file(&tmp);
        let mut db = Connection::open(&tmp)?;
        db.execute_batch("PRAGMA journal_mode = OFF; PRAGMA synchronous = OFF; CREATE TABLE global_descriptors (image_id INTEGER PRIMARY KEY, data BLOB NOT NULL);")?;
        let tx = db.transaction()?;
        {
            let mut ins = tx.prepare("INSERT INTO global_descriptors VALUES (?1, ?2)")?;
            for (i, row) in matrix.chunks_exact(dim).enumerate() {
                ins.execute(params![i as i64, shared::blob::to_bytes(row)])?;
            }
        }
        tx.commit()?;
        drop(db);
        std::fs::rename(&tmp, &rows_path)?;
    }
    let rows_db = Connection::open_with_flags(&rows_path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)?;
    let read_rows = |ids: &[usize]| -> Result<Vec<(usize, Vec<f32>)>> {
        let mut stmt = rows_db.prepare_cached("SELECT data FROM global_descriptors WHERE image_id = ?1")?;
        ids.iter().map(|&i| Ok((i, shared::blob::from_bytes::<f32>(&stmt.query_row([i as i64], |r| r.get::<_, Vec<u8>>(0))?).context("a stored descriptor")?))).collect()
    };
    // Retrieval recall@10: the share of a query's top 10 that are its own map's images, of
    // as many as it has (at most 10).
    let relevant_share = |q: usize, top: &[usize]| -> f64 {
        let own = scene.iter().filter(|&&k| k == scene[q]).count() - 1;
        top.iter().filter(|&&i| i < real.len() && i != q && scene[i] == scene[q]).count() as f64 / own.clamp(1, 10) as f64
    };
    let queries: Vec<usize> = (0..real.len()).collect();
    let (mut truth, mut brute_s, mut brute_recall) = (Vec::new(), Vec::new(), 0.0);
    for &q in &queries {
        let query = &matrix[q * dim..(q + 1) * dim];
        let t = Instant::now();
        let top: Vec<usize> = shared::retrieval::top_k_cosine(query, &matrix, 11).into_iter().map(|x| x.0).filter(|&i| i != q).take(10).collect();
        brute_s.push(t.elapsed().as_secs_f64());
        brute_recall += relevant_share(q, &top) / queries.len() as f64;
        truth.push(top);
    }
    let brute_mib = (matrix.len() * 4) as f64 / (1 << 20) as f64;
    println!("{}", serde_json::json!({"method": "brute force", "images": images, "dim": dim, "queries": queries.len(), "memory_mib": brute_mib, "median_query_s": median(brute_s), "retrieval_recall_at_10": brute_recall}));
    for method in methods {
        enum Built {
            Graph(DescriptorIndex),
            Scan(SignCodes),
        }
        let t = Instant::now();
        let built = match method.as_str() {
            "scan-signs" => Built::Scan(SignCodes::build(&matrix, dim)?),
            other => {
                let coding = IndexCoding::parse(other.strip_prefix("graph-").with_context(|| format!("unknown method {other}: scan-signs, graph-signs, graph-i8 or graph-f16"))?)?;
                Built::Graph(DescriptorIndex::build(&matrix, dim, IndexSettings { coding, ..Default::default() })?)
            }
        };
        let build_s = t.elapsed().as_secs_f64();
        let memory = match &built {
            Built::Graph(g) => g.memory_bytes(),
            Built::Scan(c) => c.memory_bytes(),
        };
        for &shortlist in shortlists {
            let (mut times, mut shortlist_times, mut same, mut recall) = (Vec::new(), Vec::new(), 0usize, 0.0);
            for (&q, truth) in queries.iter().zip(&truth) {
                let query = &matrix[q * dim..(q + 1) * dim];
                let t = Instant::now();
                let list = match &built {
                    Built::Graph(g) => g.shortlist(query, shortlist + 1)?,
                    Built::Scan(c) => c.shortlist(query, shortlist + 1, None)?,
                };
                shortlist_times.push(t.elapsed().as_secs_f64());
                let list: Vec<usize> = list.into_iter().filter(|&i| i != q).collect();
                let top: Vec<usize> = rerank(query, &read_rows(&list)?, 10).into_iter().map(|x| x.0).collect();
                times.push(t.elapsed().as_secs_f64());
                same += top.iter().filter(|i| truth.contains(i)).count();
                recall += relevant_share(q, &top) / queries.len() as f64;
            }
            println!(
                "{}",
                serde_json::json!({
                    "method": method, "images": images, "dim": dim, "shortlist": shortlist, "build_s": build_s,
                    "memory_mib": memory as f64 / (1 << 20) as f64, "median_query_s": median(times), "median_shortlist_s": median(shortlist_times),
                    "retrieval_recall_at_10": recall, "retrieval_recall_of_brute_force": recall / brute_recall,
                    "top10_shared_with_brute_force": same as f64 / (10 * queries.len()) as f64,
                })
            );
        }
    }
    Ok(())
}

/// One image row of the source bundle.
struct ImageRow {
    id: i64,
    name: String,
    camera_id: i64,
    pose: Option<Pose>,
    sha256: String,
    intrinsics_source: String,
    exif_camera: Option<String>,
}

fn tile(src: &Path, images: usize, out: &Path) -> Result<()> {
    // The scene scale and the extent come from the source read whole (and checked).
    let source = shared::bundle::MapBundle::open(src)?;
    let scene_scale = source.scene_scale();
    let (lo, hi) = source.points.iter().fold(([f64::MAX; 3], [f64::MIN; 3]), |(mut lo, mut hi), p| {
        for k in 0..3 {
            lo[k] = lo[k].min(p.xyz[k]);
            hi[k] = hi[k].max(p.xyz[k]);
        }
        (lo, hi)
    });
    let spacing = 2.0 * (0..3).map(|k| hi[k] - lo[k]).fold(scene_scale, f64::max);
    let n = source.images.len();
    let points = source.points.len() as i64;
    let tiles = images.div_ceil(n).max(1);
    let columns = (tiles as f64).sqrt().ceil() as usize;
    drop(source);

    let tmp: PathBuf = out.with_extension("tiling");
    std::fs::copy(src, &tmp).with_context(|| format!("cannot copy {} to {}", src.display(), tmp.display()))?;
    let mut db = Connection::open(&tmp)?;
    db.execute_batch("PRAGMA journal_mode = OFF; PRAGMA synchronous = OFF;")?;
    let image_rows: Vec<ImageRow> = db
        .prepare("SELECT image_id, name, camera_id, registered, qw, qx, qy, qz, tx, ty, tz, content_sha256, intrinsics_source, exif_camera FROM images ORDER BY image_id")?
        .query_map([], |r| {
            let registered: i64 = r.get(3)?;
            let pose = if registered == 1 { Some(Pose::from_qt([r.get(4)?, r.get(5)?, r.get(6)?, r.get(7)?], [r.get(8)?, r.get(9)?, r.get(10)?])) } else { None };
            Ok(ImageRow { id: r.get(0)?, name: r.get(1)?, camera_id: r.get(2)?, pose, sha256: r.get(11)?, intrinsics_source: r.get(12)?, exif_camera: r.get(13)? })
        })?
        .collect::<rusqlite::Result<_>>()?;
    type KeypointRow = (i64, i64, i64, Vec<u8>, Vec<u8>, Vec<u8>, Vec<u8>, Vec<u8>);
    let keypoints: Vec<KeypointRow> = db
        .prepare("SELECT image_id, extractor_id, count, xy, scale, scores, labels, point_ids FROM keypoints")?
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?, r.get(5)?, r.get(6)?, r.get(7)?)))?
        .collect::<rusqlite::Result<_>>()?;
    let descriptors: Vec<(i64, i64, i64, Vec<u8>)> =
        db.prepare("SELECT image_id, extractor_id, dim, data FROM descriptors")?.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)))?.collect::<rusqlite::Result<_>>()?;
    type PointRow = (i64, [f64; 3], [i64; 3], f64, i64, f64, i64);
    let point_rows: Vec<PointRow> = db
        .prepare("SELECT point_id, x, y, z, r, g, b, reprojection_error, label, vote_share, num_observations FROM points3d ORDER BY point_id")?
        .query_map([], |r| Ok((r.get(0)?, [r.get(1)?, r.get(2)?, r.get(3)?], [r.get(4)?, r.get(5)?, r.get(6)?], r.get(7)?, r.get(8)?, r.get(9)?, r.get(10)?)))?
        .collect::<rusqlite::Result<_>>()?;
    let observations: Vec<[i64; 4]> =
        db.prepare("SELECT point_id, image_id, extractor_id, keypoint_index FROM observations")?.query_map([], |r| Ok([r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?]))?.collect::<rusqlite::Result<_>>()?;
    let globals: Vec<(i64, Vec<u8>)> = db.prepare("SELECT image_id, data FROM global_descriptors")?.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?.collect::<rusqlite::Result<_>>()?;

    // A source that stores retrieval codes gets them for every tile's descriptors too.
    let with_codes: bool = db.query_row("SELECT COUNT(*) FROM sqlite_master WHERE name = 'retrieval_codes'", [], |r| r.get::<_, i64>(0))? > 0
        && db.query_row("SELECT COUNT(*) FROM retrieval_codes", [], |r| r.get::<_, i64>(0))? == globals.len() as i64;
    let tx = db.transaction()?;
    {
        let mut ins_img = tx.prepare("INSERT INTO images VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14)")?;
        let mut ins_kp = tx.prepare("INSERT INTO keypoints VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)")?;
        let mut ins_desc = tx.prepare("INSERT INTO descriptors VALUES (?1, ?2, ?3, ?4)")?;
        let mut ins_pt = tx.prepare("INSERT INTO points3d VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11)")?;
        let mut ins_obs = tx.prepare("INSERT INTO observations VALUES (?1, ?2, ?3, ?4)")?;
        let mut ins_g = tx.prepare("INSERT INTO global_descriptors VALUES (?1, ?2)")?;
        for t in 1..tiles {
            let offset = nalgebra::Vector3::new((t % columns) as f64 * spacing, (t / columns) as f64 * spacing, 0.0);
            let (image_base, point_base) = (t as i64 * n as i64, t as i64 * points);
            for im in &image_rows {
                // Moving the world by `offset` moves each camera with it: t' = t - R offset.
                let pose = im.pose.map(|p| Pose { rotation: p.rotation, translation: p.translation - p.rotation * offset });
                let (q, tr) = match pose {
                    Some(p) => (p.qvec().map(Some), p.tvec().map(Some)),
                    None => ([None; 4], [None; 3]),
                };
                let name = format!("tile{t:05}/{}", im.name);
                ins_img.execute(params![im.id + image_base, name, im.camera_id, pose.is_some() as i64, q[0], q[1], q[2], q[3], tr[0], tr[1], tr[2], im.sha256, im.intrinsics_source, im.exif_camera])?;
            }
            for (img, ex, count, xy, scale, scores, labels, point_ids) in &keypoints {
                let ids: Vec<i64> = shared::blob::from_bytes::<i64>(point_ids).context("a point_ids blob of the source")?.into_iter().map(|p| if p >= 0 { p + point_base } else { p }).collect();
                ins_kp.execute(params![img + image_base, ex, count, xy, scale, scores, labels, shared::blob::to_bytes(&ids)])?;
            }
            for (img, ex, dim, data) in &descriptors {
                ins_desc.execute(params![img + image_base, ex, dim, data])?;
            }
            for (id, xyz, rgb, error, label, share, observed) in &point_rows {
                ins_pt.execute(params![id + point_base, xyz[0] + offset.x, xyz[1] + offset.y, xyz[2] + offset.z, rgb[0], rgb[1], rgb[2], error, label, share, observed])?;
            }
            for [p, img, ex, k] in &observations {
                ins_obs.execute(params![p + point_base, img + image_base, ex, k])?;
            }
            let mut rng = ChaCha8Rng::seed_from_u64(t as u64);
            for (img, data) in &globals {
                let g = shared::blob::from_bytes::<f32>(data).context("a global descriptor of the source")?;
                let keyed = keyed_copy(&g, &mut rng);
                ins_g.execute(params![img + image_base, shared::blob::to_bytes(&keyed)])?;
                if with_codes {
                    tx.execute("INSERT INTO retrieval_codes VALUES (?1, ?2)", params![img + image_base, shared::blob::to_bytes(&shared::retrieval::index::sign_words(&keyed))])?;
                }
            }
            if t % 50 == 0 {
                eprintln!("tile {t} of {tiles}");
            }
        }
        let rows: serde_json::Value = serde_json::from_str(&tx.query_row("SELECT value FROM metadata WHERE key = 'table_rows'", [], |r| r.get::<_, String>(0))?)?;
        let mut rows = rows.as_object().cloned().context("table_rows is not an object")?;
        for table in ["images", "keypoints", "descriptors", "points3d", "observations", "global_descriptors"].into_iter().chain(with_codes.then_some("retrieval_codes")) {
            let count: i64 = tx.query_row(&format!("SELECT COUNT(*) FROM {table}"), [], |r| r.get(0))?;
            rows.insert(table.into(), count.into());
        }
        tx.execute("UPDATE metadata SET value = ?1 WHERE key = 'table_rows'", [serde_json::Value::Object(rows).to_string()])?;
        tx.execute("INSERT OR REPLACE INTO metadata VALUES ('scene_scale', ?1)", [scene_scale.to_string()])?;
        tx.execute("INSERT OR REPLACE INTO metadata VALUES ('tiled_from', ?1)", [format!("{} tiles of {} ({n} images each)", tiles, src.display())])?;
    }
    tx.commit()?;
    drop(db);
    std::fs::rename(&tmp, out).with_context(|| format!("cannot rename {} to {}", tmp.display(), out.display()))?;
    eprintln!("{}: {} images ({tiles} tiles of {n}), {:.1} MB", out.display(), tiles * n, std::fs::metadata(out)?.len() as f64 / 1e6);
    Ok(())
}
