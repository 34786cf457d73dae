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
