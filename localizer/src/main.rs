//! `localizer`: query images against a map bundle.
use clap::Parser;

#[derive(Parser)]
#[command(version, about = "Localize query images against a semantic map bundle (see README.md)")]
struct Cli {}

fn main() {
    let _ = Cli::parse();
    eprintln!("localizer: not implemented yet (issue \"Localizer\")");
    std::process::exit(2);
}
