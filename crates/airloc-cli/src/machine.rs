//! The machine a measurement ran on, named the way docs/benchmarks.md heads each table: cores,
//! CPU, vector width, device, date and the command, on one line that `airloc bench` prints.

/// The widest vector instructions this CPU offers that the kernels use.
pub(crate) fn simd() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            "AVX-512"
        } else if std::arch::is_x86_feature_detected!("avx2") {
            "AVX2 (no AVX-512)"
        } else {
            "neither AVX2 nor AVX-512"
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        std::env::consts::ARCH
    }
}

/// `2 cores of an AMD EPYC (family 26 model 2), AVX-512`: the threads this process may use and
/// the CPU's name from /proc/cpuinfo (with its family and model where the name alone is vague).
fn describe() -> String {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |key: &str| {
        info.lines()
            .find(|l| l.split(':').next().is_some_and(|k| k.trim() == key))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
            .filter(|v| !v.is_empty())
    };
    let mut cpu = field("model name").unwrap_or_else(|| std::env::consts::ARCH.to_string());
    if !cpu.chars().any(|c| c.is_ascii_digit())
        && let (Some(family), Some(model)) = (field("cpu family"), field("model"))
    {
        cpu = format!("{cpu} (family {family} model {model})");
    }
    let plural = if cores == 1 { "core" } else { "cores" };
    format!("{cores} {plural} of {cpu}, {}", simd())
}

/// Today's date in UTC, `YYYY-MM-DD`.
fn today() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (y, m, d) = civil_from_days((secs / 86_400) as i64);
    format!("{y:04}-{m:02}-{d:02}")
}

/// The proleptic Gregorian date of a day counted from 1970-01-01 (H. Hinnant's algorithm).
fn civil_from_days(days: i64) -> (i64, u32, u32) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

/// The line above a table of measurements: the machine, the device, the date and the command
/// this process was started with.
pub(crate) fn heading(device: &str) -> String {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let command = std::iter::once("airloc".to_string())
        .chain(args)
        .collect::<Vec<_>>()
        .join(" ");
    format!("{}, {device}, {}: `{command}`", describe(), today())
}

#[cfg(test)]
mod tests {
    use super::{civil_from_days, describe, heading, simd};

    #[test]
    fn days_become_dates() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(59), (1970, 3, 1));
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
        assert_eq!(civil_from_days(20_811), (2026, 12, 24));
        assert_eq!(civil_from_days(-1), (1969, 12, 31));
    }

    #[test]
    fn a_heading_names_the_cores_the_cpu_the_date_and_the_command() {
        let line = heading("flex (CPU)");
        let machine = describe();
        assert!(
            machine.contains(" of ") && machine.ends_with(simd()),
            "{machine}"
        );
        assert!(line.starts_with(&machine), "{line}");
        let date = line
            .split(", ")
            .find(|part| {
                part.len() > 10 && part.as_bytes()[4] == b'-' && part.as_bytes()[7] == b'-'
            })
            .expect("a date in the heading");
        assert!(date[..4].parse::<u32>().is_ok_and(|y| y >= 2024), "{line}");
        assert!(line.contains(": `airloc"), "{line}");
    }
}
