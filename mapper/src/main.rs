//! `mapper`: database images to one semantic map bundle.
use clap::Parser;

#[derive(Parser)]
#[command(version, about = "Build semantic map bundles from database images (see README.md)")]
struct Cli {}

fn main() {
    let _ = Cli::parse();
    eprintln!("mapper: the map builder is not implemented yet (issue \"Mapper\")");
    std::process::exit(2);
}
