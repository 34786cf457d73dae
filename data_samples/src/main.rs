//! `make-scene`: renders a synthetic street scene (mapping + query images, poses,
//! intrinsics, labels, depth, scene.json) into a folder.

use clap::Parser;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(name = "make-scene", about = "Render a synthetic street scene for visual localization tests")]
struct Args {
    /// Output folder (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Scene seed: the same seed gives byte-identical output.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    #[arg(long, default_value_t = 640)]
    width: u32,
    #[arg(long, default_value_t = 480)]
    height: u32,
    /// Number of mapping images.
    #[arg(long, default_value_t = 12)]
    mapping: usize,
    /// Number of query images.
    #[arg(long, default_value_t = 8)]
    queries: usize,
    /// n x n colour samples per pixel.
    #[arg(long, default_value_t = 2)]
    supersample: u32,
    /// Do not write the depth/<stem>.png jet previews.
    #[arg(long)]
    no_depth_preview: bool,
    /// Also write labels_color/<stem>.png (Cityscapes palette) previews.
    #[arg(long)]
    label_preview: bool,
    /// 2 (or more): a later survey of the same street, with up to two facades repainted
    /// (one per side that both walks see well; listed in changes.json), walked from other viewpoints (mapping/survey2_NNN.png).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    survey: u32,
    /// `X,Y`: where the street lies in a district (metres); the pose files are written in
    /// that frame, so that streets rendered apart (other seeds) make one map together.
    #[arg(long, value_parser = parse_origin, default_value = "0,0", allow_hyphen_values = true)]
    origin: [f64; 2],
}

fn parse_origin(text: &str) -> Result<[f64; 2], String> {
    match text.split(',').map(|v| v.trim().parse::<f64>()).collect::<Result<Vec<f64>, _>>() {
        Ok(v) if v.len() == 2 && v.iter().all(|x| x.is_finite()) => Ok([v[0], v[1]]),
        _ => Err(format!("'{text}': give the street's place as X,Y in metres, e.g. 0,70")),
    }
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let opts = data_samples::Options {
        seed: a.seed,
        width: a.width,
        height: a.height,
        mapping: a.mapping,
        queries: a.queries,
        supersample: a.supersample.max(1),
        depth_preview: !a.no_depth_preview,
        label_preview: a.label_preview,
        survey: a.survey,
        origin: a.origin,
    };
    let s = data_samples::generate(&a.out, &opts)?;
    println!(
        "wrote {} mapping + {} query images ({}x{}) to {} in {:.2} s (rendering {:.2} s)",
        s.mapping,
        s.queries,
        s.width,
        s.height,
        s.out_dir.display(),
        s.total_seconds,
        s.render_seconds
    );
    Ok(())
}
