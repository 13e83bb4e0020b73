//! What the binary says on stderr besides its results: log lines through `tracing` (`-q`, `-v`,
//! `RUST_LOG`) and the progress bars, which `-q` hides.

use std::sync::atomic::{AtomicBool, Ordering};

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget};
use tracing_subscriber::EnvFilter;

static QUIET: AtomicBool = AtomicBool::new(false);

/// The crates whose lines are shown at the chosen level; others say warnings and errors only.
const OURS: [&str; 7] = [
    "airloc",
    "airloc_data",
    "airloc_infer",
    "airloc_model",
    "airloc_serve",
    "airloc_train",
    // The service's access log (one line per request, with its id).
    "tower_http::trace",
];

/// The filter `-q` (errors only) or `-v` (debug; `-vv` trace) asks for: this project's lines
/// at info by default. `RUST_LOG`, when set, replaces it.
pub(crate) fn directives(quiet: bool, verbose: u8) -> String {
    let level = match (quiet, verbose) {
        (true, _) => return "error".into(),
        (false, 0) => "info",
        (false, 1) => "debug",
        (false, _) => "trace",
    };
    let mut d = vec!["warn".to_string()];
    d.extend(OURS.iter().map(|c| format!("{c}={level}")));
    d.join(",")
}

/// Start logging to stderr. `service`: lines carry their time, as an access log needs.
pub(crate) fn init(quiet: bool, verbose: u8, service: bool) {
    QUIET.store(quiet, Ordering::Relaxed);
    let filter = EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| EnvFilter::new(directives(quiet, verbose)));
    let fmt = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    // A second init (tests call main's pieces) keeps the first.
    let _ = if service {
        fmt.try_init()
    } else {
        fmt.without_time().with_target(false).try_init()
    };
}

/// Whether `-q` was given: errors only on stderr.
pub(crate) fn quiet() -> bool {
    QUIET.load(Ordering::Relaxed)
}

/// A status line (what was written, how long it took) on stderr, silenced by `-q`: standard
/// output carries results alone.
macro_rules! status {
    ($($arg:tt)*) => {
        if !$crate::log::quiet() {
            eprintln!($($arg)*);
        }
    };
}
pub(crate) use status;

fn target() -> ProgressDrawTarget {
    if QUIET.load(Ordering::Relaxed) {
        ProgressDrawTarget::hidden()
    } else {
        ProgressDrawTarget::stderr()
    }
}

/// A progress bar of `len` steps (hidden by `-q`).
pub(crate) fn bar(len: u64) -> ProgressBar {
    ProgressBar::with_draw_target(Some(len), target())
}

/// A spinner (hidden by `-q`).
pub(crate) fn spinner() -> ProgressBar {
    let s = ProgressBar::new_spinner();
    s.set_draw_target(target());
    s
}

/// Bars drawn together (hidden by `-q`).
pub(crate) fn multi() -> MultiProgress {
    MultiProgress::with_draw_target(target())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quiet_is_errors_only_and_verbose_raises_our_crates_only() {
        assert_eq!(directives(true, 3), "error");
        let d = directives(false, 0);
        assert!(d.starts_with("warn,airloc=info,"), "{d}");
        assert!(d.contains("tower_http::trace=info"), "{d}");
        assert!(directives(false, 1).contains("airloc_serve=debug"));
        assert!(directives(false, 2).contains("airloc_train=trace"));
        for v in 0..3 {
            EnvFilter::try_new(directives(false, v)).expect("a valid filter");
        }
    }
}
