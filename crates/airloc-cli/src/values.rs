//! The one check every number option gets when it is parsed: a finite number within the
//! option's range. NaN, infinities and numbers outside are usage mistakes (exit status 2) that
//! name the range, before any work starts.

use std::str::FromStr;

/// Where an option's number must lie: from `lo` to `hi`, each end in or out.
#[derive(Debug, Clone, Copy)]
pub struct Within {
    lo: f64,
    hi: f64,
    lo_in: bool,
    hi_in: bool,
}

/// 0 or more (a time, a margin, a weight).
pub const NON_NEGATIVE: Within = Within::new(0.0, f64::INFINITY, true, false);
/// Above 0 (a learning rate, a period).
pub const POSITIVE: Within = Within::new(0.0, f64::INFINITY, false, false);
/// From 0 to 1, both in (a share, a threshold on a probability).
pub const UNIT: Within = Within::new(0.0, 1.0, true, true);
/// From 0 up to 1, 1 out (a chance that must leave something: dropout, the unknown share).
pub const CHANCE: Within = Within::new(0.0, 1.0, true, false);
/// Above 0 up to 1 (a target precision).
pub const PROBABILITY: Within = Within::new(0.0, 1.0, false, true);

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
pub fn number<T>(within: Within) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync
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
