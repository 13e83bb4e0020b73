//! One behaviour in every command: stdout holds the results and nothing else, so `-q` leaves
//! it as it was and empties stderr. Each command of the walk runs twice, in two folders with
//! the same relative paths, once with `-q`: the two stdouts must match (digits aside, since
//! timings vary from run to run), the quiet stderr must be empty, and the loud one is where
//! the status lines went.

use std::path::{Path, PathBuf};
use std::process::Output;

mod common;
use common::{airloc_in, config};

/// `airloc args` run in `dir`, with `-q` when `quiet`.
fn run(dir: &Path, args: &[&str], quiet: bool) -> Output {
    let quiet_args: Vec<&str> = args.iter().copied().chain(["-q"]).collect();
    airloc_in(dir, if quiet { &quiet_args } else { args })
}

/// The lines of `out`, sorted (the quickstart's trainings print from two threads, in either
/// order), each with every run of digits (a timing, a count, a score) as `#`, a time's unit
/// as `T` (a timing may print in µs one run and in ms the next), runs of spaces as one (a
/// padded column widens with its number), and the command line a table names without its
/// `-q`.
fn masked(out: &[u8]) -> Vec<String> {
    let mut s = String::new();
    for c in String::from_utf8_lossy(out).chars() {
        match (c.is_ascii_digit(), s.ends_with('#')) {
            (true, true) => {}
            (true, false) => s.push('#'),
            _ => s.push(c),
        }
    }
    let s = s.replace(" -q`", "`");
    let s = ["# µs", "# ms", "# s"]
        .iter()
        .fold(s, |s, unit| s.replace(unit, "# T"));
    let mut lines: Vec<String> = s
        .lines()
        .map(|l| l.split_whitespace().collect::<Vec<_>>().join(" "))
        .collect();
    lines.sort();
    lines
}

fn path(p: PathBuf) -> String {
    p.to_str().expect("a UTF-8 path").to_string()
}

/// The walk: every command a user runs, in an order where each finds what the earlier ones
/// wrote. `serve` is checked by serve.rs (its log goes to stderr, its answers to the client).
fn walk() -> Vec<Vec<String>> {
    let parity = airloc_testkit::parity();
    let (reloc, photo) = (
        airloc_testkit::reloc_mini(),
        parity.join("superpoint_image.png"),
    );
    let sp = parity.join("superpoint_dataparallel.pth");
    let room = "world/database_raw/synthetic/test00/rooms";
    let base = "--data world --netvlad nv.bpk";
    let steps = [
        "dataset generate --out world --size tiny --seed 3".to_string(),
        "dataset stats --data world".into(),
        format!("dataset import --data {} --out cache", path(reloc)),
        "netvlad init --data world --building train00 --k 3 --samples 3000 --out nv.bpk".into(),
        "checkpoint info nv.bpk".into(),
        "checkpoint convert --kind netvlad nv.bpk nv.safetensors".into(),
        format!("db build {base} --building test00 --out db.safetensors"),
        "db info db.safetensors".into(),
        format!(
            "calibrate {base} --building val00 --distractors train00 --k 1 --method appearance \
             --out cal.json"
        ),
        format!(
            "eval {base} --building test00 --k 1 --method appearance --calibration cal.json \
             --unknown-rooms 0.34 --json ev.json --predictions p.json --plot ev.png"
        ),
        format!(
            "locate --db db.safetensors --netvlad nv.bpk --points {room}/ROOM/points/0.pkl \
             --mask {room}/ROOM/raw_data/0_instance-seg.png --method appearance"
        ),
        format!(
            "extract --image {} --superpoint {} --out photo",
            path(photo),
            path(sp)
        ),
        format!(
            "train --config {} --data world --building train00 --val-building val00 \
             --netvlad nv.bpk --epochs 1 --out geometry",
            path(config("train_geometry_synthetic.toml"))
        ),
        format!(
            "train objects --config {} --encoder gcn --data world --building train00 \
             --val-building test00 --epochs 1 --out gcn",
            path(config("train_objects_synthetic.toml"))
        ),
        "parity".into(),
        "bench --seconds 0 --no-superpoint".into(),
        "quickstart --size tiny --data qs/world --checkpoints qs/ck --results qs/results".into(),
        "completions bash".into(),
        "man".into(),
    ];
    steps
        .iter()
        .map(|s| s.split_whitespace().map(String::from).collect())
        .collect()
}

#[test]
fn every_command_prints_its_results_alone_on_stdout_and_q_silences_the_rest() {
    let top = tempfile::tempdir().unwrap();
    let (loud, quiet) = (top.path().join("loud"), top.path().join("quiet"));
    std::fs::create_dir_all(&loud).unwrap();
    std::fs::create_dir_all(&quiet).unwrap();
    for step in walk() {
        let mut args: Vec<String> = step.clone();
        // The first room of the world's test building, named as the dataset lists it.
        for a in args.iter_mut().filter(|a| a.contains("/ROOM/")) {
            let rooms = loud.join("world/database_raw/synthetic/test00/rooms");
            let first = &airloc_data::reloc::subdirs(&rooms).unwrap()[0];
            *a = a.replace("ROOM", first);
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let (l, q) = (run(&loud, &args, false), run(&quiet, &args, true));
        let shown = |o: &Output| {
            format!(
                "stdout:\n{}\nstderr:\n{}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr)
            )
        };
        assert!(l.status.success(), "airloc {args:?}\n{}", shown(&l));
        assert!(q.status.success(), "airloc -q {args:?}\n{}", shown(&q));
        assert!(
            q.stderr.is_empty(),
            "airloc -q {args:?} wrote to stderr:\n{}",
            shown(&q)
        );
        assert_eq!(
            masked(&l.stdout),
            masked(&q.stdout),
            "airloc {args:?}: stdout differs with -q\nloud {}\nquiet {}",
            shown(&l),
            shown(&q)
        );
        // A command that writes files says so on stderr, and not on stdout: a status line is
        // not a result. (`train` reports its epochs and checkpoints as its result, on stdout.)
        let says = [
            ("dataset generate", "generated "),
            ("dataset import", "imported "),
            ("netvlad init", "k-means ("),
            ("checkpoint convert", "wrote "),
            ("db build", "built "),
            ("calibrate", "wrote "),
            ("eval", "wrote "),
            ("extract", " images extracted"),
            ("quickstart", "wrote "),
        ];
        let line = step.join(" ");
        if let Some((_, word)) = says.iter().find(|(c, _)| line.starts_with(c)) {
            let (out, err) = (
                String::from_utf8_lossy(&l.stdout),
                String::from_utf8_lossy(&l.stderr),
            );
            assert!(
                err.contains(word) && !out.lines().any(|l| l.contains(word)),
                "airloc {args:?}: `{word}` belongs on stderr alone\n{}",
                shown(&l)
            );
        }
    }
}
