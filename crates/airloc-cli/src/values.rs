//! The checks options get as clap parses them, before any work starts: every number option a
//! finite number within its range, every output path a file of its format. A mistake is a
//! usage error (exit status 2) naming the flag and what was expected.

use std::path::{Path, PathBuf};
use std::str::FromStr;

/// Where an option's number must lie: from `lo` to `hi`, each end in or out.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Within {
    lo: f64,
    hi: f64,
    lo_in: bool,
    hi_in: bool,
}

/// 0 or more (a time, a margin, a weight).
pub(crate) const NON_NEGATIVE: Within = Within::new(0.0, f64::INFINITY, true, false);
/// Above 0 (a learning rate, a period).
pub(crate) const POSITIVE: Within = Within::new(0.0, f64::INFINITY, false, false);
/// From 0 to 1, both in (a share, a threshold on a probability).
pub(crate) const UNIT: Within = Within::new(0.0, 1.0, true, true);
/// From 0 up to 1, 1 out (a chance that must leave something: dropout, the unknown share).
pub(crate) const CHANCE: Within = Within::new(0.0, 1.0, true, false);
/// Above 0 up to 1 (a target precision).
pub(crate) const PROBABILITY: Within = Within::new(0.0, 1.0, false, true);

impl Within {
    const fn new(lo: f64, hi: f64, lo_in: bool, hi_in: bool) -> Self {
        Self {
            lo,
            hi,
            lo_in,
            hi_in,
        }
    }

    fn holds(self, v: f64) -> bool {
        let above = if self.lo_in {
            v >= self.lo
        } else {
            v > self.lo
        };
        let below = if self.hi_in {
            v <= self.hi
        } else {
            v < self.hi
        };
        v.is_finite() && above && below
    }

    /// `at least 0`, `above 0`, `in [0, 1)`.
    fn describe(self) -> String {
        if self.hi.is_infinite() {
            let word = if self.lo_in { "at least" } else { "above" };
            return format!("{word} {}", self.lo);
        }
        let (open, close) = (
            if self.lo_in { '[' } else { '(' },
            if self.hi_in { ']' } else { ')' },
        );
        format!("in {open}{}, {}{close}", self.lo, self.hi)
    }
}

/// The value parser of a number option of type `T` (`f32` or `f64`) within `within`.
pub(crate) fn number<T>(within: Within) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync
where
    T: FromStr + Into<f64> + Copy + Send + Sync + 'static,
{
    move |s: &str| {
        let v: T = s
            .trim()
            .parse()
            .map_err(|_| format!("expected a number {}", within.describe()))?;
        if within.holds(v.into()) {
            Ok(v)
        } else {
            Err(format!("expected a finite number {}", within.describe()))
        }
    }
}

/// The value parser of an output path: `-` (standard output) where `stdout` allows it, else a
/// file that is not a folder, under folders that exist or can be made (the nearest existing one
/// is a folder), named with one of `extensions` (the format written).
pub(crate) fn output(
    extensions: &'static [&'static str],
    stdout: bool,
) -> impl Fn(&str) -> Result<PathBuf, String> + Clone + Send + Sync {
    move |s: &str| {
        let path = PathBuf::from(s);
        output_fits(&path, extensions, stdout).map(|()| path)
    }
}

/// The value parser of an output folder: not `-`, not a file, under folders that exist or can
/// be made.
pub(crate) fn output_folder(s: &str) -> Result<PathBuf, String> {
    let path = PathBuf::from(s);
    if s == "-" {
        return Err("a folder of files cannot go to standard output; name a folder".into());
    }
    if path.exists() && !path.is_dir() {
        return Err("a file, not a folder".into());
    }
    nearest_is_folder(&path).map(|()| path)
}

/// The nearest ancestor of `path` that exists is a folder.
fn nearest_is_folder(path: &Path) -> Result<(), String> {
    let existing = path
        .ancestors()
        .skip(1)
        .find(|a| a.as_os_str().is_empty() || a.exists())
        .filter(|a| !a.as_os_str().is_empty());
    match existing {
        Some(a) if !a.is_dir() => Err(format!("{} is a file, not a folder", a.display())),
        _ => Ok(()),
    }
}

fn output_fits(path: &Path, extensions: &[&str], stdout: bool) -> Result<(), String> {
    if path.as_os_str() == "-" {
        return match stdout {
            true => Ok(()),
            false => Err("this output cannot go to standard output; name a file".into()),
        };
    }
    if path.is_dir() {
        return Err("a folder; name a file in it".into());
    }
    nearest_is_folder(path)?;
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    if !extensions.iter().any(|x| x.eq_ignore_ascii_case(ext)) {
        let names: Vec<String> = extensions.iter().map(|x| format!(".{x}")).collect();
        return Err(format!(
            "this output is written as {}; name such a file",
            names.join(" or ")
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_are_finite_and_in_range() {
        let t = number::<f32>(NON_NEGATIVE);
        assert_eq!(t("0.1"), Ok(0.1f32));
        assert_eq!(t("0"), Ok(0.0));
        for bad in ["nan", "NaN", "inf", "-inf", "-1", "x", ""] {
            assert!(t(bad).is_err(), "{bad}");
        }
        assert_eq!(t("-1").unwrap_err(), "expected a finite number at least 0");
        let p = number::<f64>(PROBABILITY);
        assert!(p("0").is_err() && p("1").is_ok() && p("1.5").is_err());
        assert_eq!(p("2").unwrap_err(), "expected a finite number in (0, 1]");
        let c = number::<f64>(CHANCE);
        assert!(c("0").is_ok() && c("1").is_err());
        assert!(number::<f64>(POSITIVE)("0").is_err());
        assert!(number::<f64>(UNIT)("1").is_ok());
    }
}
