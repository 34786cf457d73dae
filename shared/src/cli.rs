//! What the command-line tools share (the `cli` feature, which only they enable): one
//! style of progress bars, hidden when asked to be quiet or when stderr is not a terminal
//! (indicatif draws nothing there), a mapping run's among them; and how a command's result becomes
//! its message and exit status.

use std::process::ExitCode;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};

use crate::features::{DescriptorScore, ExtractionConfig};
use crate::mapping::MappingObserver;

/// The feature extraction settings a map is built with (the rest keep their defaults).
#[derive(clap::Args, Debug, Clone)]
pub struct ExtractionArgs {
    /// Longest image side the networks see (default: the profile's).
    #[arg(long)]
    pub max_image_size: Option<u32>,
    /// Longest image side the segmentation network sees (default: the profile's, else --max-image-size).
    #[arg(long)]
    pub segmentation_max_image_size: Option<u32>,
    /// Keypoints per extractor and image (default: the profile's).
    #[arg(long)]
    pub max_keypoints: Option<usize>,
    /// The score s of the enhanced R2D2 descriptor d' = d x s (Eq. 2), for `-enhanced` extractors.
    #[arg(long, value_enum, default_value = "reliability")]
    pub descriptor_score: DescriptorScore,
    /// Use s as it is, in [detection threshold, 1], instead of rescaled to [0, 1].
    #[arg(long)]
    pub descriptor_score_raw: bool,
    /// Refine the dense extractors' keypoints to sub-pixel position on their score maps
    /// (default: the profile's, on for `standard` and `accurate`); `--subpixel false` keeps
    /// them on integer pixels.
    #[arg(long, num_args = 0..=1, default_missing_value = "true", value_name = "true|false")]
    pub subpixel: Option<bool>,
}

impl ExtractionArgs {
    /// `base` (a profile's settings) with what these flags give.
    pub fn apply(&self, base: ExtractionConfig) -> ExtractionConfig {
        ExtractionConfig {
            max_image_size: self.max_image_size.unwrap_or(base.max_image_size),
            segmentation_max_image_size: self.segmentation_max_image_size.or(base.segmentation_max_image_size),
            max_keypoints: self.max_keypoints.unwrap_or(base.max_keypoints),
            descriptor_score: self.descriptor_score,
            descriptor_score_rescaled: !self.descriptor_score_raw,
            subpixel: self.subpixel.unwrap_or(base.subpixel),
            ..base
        }
    }
}

/// A bar of `len` steps labelled `what`.
pub fn bar(len: usize, what: &str, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len as u64);
    pb.set_style(
        ProgressStyle::with_template("{prefix:>12} [{bar:30}] {pos}/{len} {msg} (eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_prefix(what.to_string());
    pb
}

/// A spinner labelled `what`, for work of unknown length.
pub fn spinner(what: &str, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new_spinner();
    pb.set_style(ProgressStyle::with_template("{prefix:>12} {spinner} {msg} {elapsed}").unwrap_or_else(|_| ProgressStyle::default_spinner()));
    pb.set_prefix(what.to_string());
    pb.enable_steady_tick(Duration::from_millis(200));
    pb
}

/// A mapping run's progress as bars (a stage image by image) and spinners (the others),
/// its notes unless quiet, its warnings always.
pub struct MappingProgress {
    quiet: bool,
    stage: &'static str,
    bar: ProgressBar,
}

impl MappingProgress {
    pub fn new(quiet: bool) -> Self {
        MappingProgress { quiet, stage: "", bar: ProgressBar::hidden() }
    }
}

impl MappingObserver for MappingProgress {
    fn stage_started(&mut self, stage: &'static str, items: Option<usize>, detail: &str) {
        self.stage = stage;
        self.bar = match items {
            Some(n) => bar(n, stage, self.quiet),
            None => spinner(stage, self.quiet),
        };
        if !detail.is_empty() {
            self.bar.set_message(detail.to_string());
        }
    }

    fn item_done(&mut self, name: &str) {
        self.bar.set_message(name.to_string());
        self.bar.inc(1);
    }

    /// On the spinner; printed instead when stderr is not a terminal (unless quiet).
    fn progress(&mut self, message: &str) {
        if self.bar.is_hidden() && !self.quiet {
            eprintln!("{}: {message}", self.stage);
        } else {
            self.bar.set_message(message.to_string());
        }
    }

    fn stage_finished(&mut self) {
        self.bar.finish_and_clear();
        self.bar = ProgressBar::hidden();
    }

    fn note(&mut self, message: &str) {
        if !self.quiet {
            self.bar.suspend(|| eprintln!("{message}"));
        }
    }

    fn warning(&mut self, message: &str) {
        self.bar.suspend(|| eprintln!("{message}"));
    }
}

/// The exit status of a command, printing its error (with every cause) as `TOOL: error:`.
/// A closed output pipe (`TOOL ... | head`) is not an error of the tool's.
pub fn exit_code(tool: &str, result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.chain().any(|c| c.downcast_ref::<std::io::Error>().is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{tool}: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Flags {
        #[command(flatten)]
        extraction: ExtractionArgs,
    }

    fn subpixel_with(args: &[&str], profile_default: bool) -> bool {
        let flags = Flags::try_parse_from(std::iter::once("mapper").chain(args.iter().copied())).unwrap();
        flags.extraction.apply(ExtractionConfig { subpixel: profile_default, ..Default::default() }).subpixel
    }

    #[test]
    fn subpixel_follows_the_profile_unless_the_flag_says_otherwise() {
        assert!(subpixel_with(&[], true) && !subpixel_with(&[], false));
        assert!(subpixel_with(&["--subpixel"], false));
        assert!(!subpixel_with(&["--subpixel", "false"], true));
        assert!(subpixel_with(&["--subpixel=true"], false));
        assert!(Flags::try_parse_from(["mapper", "--subpixel", "maybe"]).is_err());
    }
}
