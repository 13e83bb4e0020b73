//! What `airloc --help` shows: the commands in groups, the first-time path first, and a worked
//! example or two under each command. Every other view of the command line (completions, the
//! man page, the usage of an error) starts from [`command`].

use clap::CommandFactory;

/// The command groups of the top-level help, in the order a newcomer meets them.
const GROUPS: &[(&str, &[&str])] = &[
    ("Start here", &["quickstart", "locate", "eval"]),
    (
        "Build and fit",
        &["dataset", "extract", "db", "calibrate", "train", "netvlad"],
    ),
    ("Serve", &["serve", "request"]),
    (
        "Check and inspect",
        &["parity", "checkpoint", "bench", "study"],
    ),
    ("Shell", &["completions", "man", "help"]),
];

/// Each command's examples, by its path under `airloc`: a test parses every one of them.
const EXAMPLES: &[(&str, &[&str])] = &[
    (
        "quickstart",
        &["airloc quickstart", "airloc quickstart --size tiny"],
    ),
    (
        "locate",
        &[
            "airloc locate --db db.safetensors --netvlad netvlad.pth --geometry geometry.pth --points points/3.pkl --mask masks/3.png",
            "airloc locate --db db.safetensors --netvlad netvlad.pth --superpoint points_model.pth --image photo.jpg --mask mask.png --explain why.png",
        ],
    ),
    (
        "eval",
        &[
            "airloc eval --data Reloc110 --split test --k 1,3 --netvlad netvlad.pth --geometry geometry.pth",
            "airloc eval --data DIR --building test00 --netvlad netvlad.pth --calibration calibration.json --unknown-rooms 0.25",
        ],
    ),
    (
        "dataset generate",
        &["airloc dataset generate --out datasets/synthetic --seed 7"],
    ),
    ("dataset import", &["airloc dataset import --data Reloc110"]),
    (
        "dataset stats",
        &["airloc dataset stats --data Reloc110 --split test"],
    ),
    (
        "extract",
        &["airloc extract --image photos/ --superpoint points_model.pth --out points/"],
    ),
    (
        "db build",
        &[
            "airloc db build --data Reloc110 --split test --netvlad netvlad.pth --geometry geometry.pth --calibration calibration.json --out test.safetensors",
        ],
    ),
    ("db info", &["airloc db info test.safetensors"]),
    (
        "calibrate",
        &[
            "airloc calibrate --data DIR --building val00 --distractors train00,train01 --netvlad netvlad.pth --geometry geometry.pth --out calibration.json",
        ],
    ),
    (
        "train",
        &[
            "airloc train --data datasets/synthetic --recipe recommended --out checkpoints/geometry",
            "airloc train --config configs/train_geometry.toml",
        ],
    ),
    (
        "train objects",
        &["airloc train objects --data datasets/synthetic --out checkpoints/gcn"],
    ),
    (
        "netvlad init",
        &[
            "airloc netvlad init --data datasets/synthetic --building train00,train01 --out netvlad.bpk",
        ],
    ),
    (
        "study geometry",
        &["airloc study geometry --world-seeds 1,2,3 --train-seeds 1,2"],
    ),
    (
        "serve",
        &[
            "airloc serve --db test.safetensors --netvlad netvlad.pth --geometry geometry.pth --listen 127.0.0.1:8080",
        ],
    ),
    (
        "request",
        &[
            "airloc request --points points/3.pkl --mask masks/3.png | curl -d @- -H 'content-type: application/json' localhost:8080/v1/locate",
        ],
    ),
    (
        "parity",
        &[
            "airloc parity",
            "airloc parity --fixtures tests/fixtures/parity --json -",
        ],
    ),
    ("checkpoint info", &["airloc checkpoint info geometry.pth"]),
    (
        "checkpoint convert",
        &["airloc checkpoint convert --kind geometry airloc_geometry_model.pth geometry.bpk"],
    ),
    (
        "bench",
        &[
            "airloc bench",
            "airloc bench --no-superpoint --json bench.json",
        ],
    ),
    ("bench serve", &["airloc bench serve"]),
    ("bench soak", &["airloc bench soak"]),
    (
        "completions",
        &["airloc completions bash > ~/.local/share/bash-completion/completions/airloc"],
    ),
    ("man", &["airloc man > ~/.local/share/man/man1/airloc.1"]),
];

/// The commands this build can only refuse: a build without `--features serve` hides them.
const SERVICE: &[&str] = &["serve", "request", "bench serve", "bench soak"];

/// The command line as this build shows it.
pub(crate) fn command() -> clap::Command {
    dress(crate::Cli::command(), !cfg!(feature = "serve"))
}

/// The command line as docs/CLI.md shows it, whatever the build: the service's commands too.
pub(crate) fn reference() -> clap::Command {
    dress(crate::Cli::command(), false)
}

/// The examples of the command at `path`: its own, else its subcommands'.
fn examples(path: &str) -> Vec<&'static str> {
    let own: Vec<&'static str> = (EXAMPLES.iter().filter(|(p, _)| *p == path))
        .flat_map(|(_, l)| l.iter().copied())
        .collect();
    if !own.is_empty() {
        return own;
    }
    let below = format!("{path} ");
    (EXAMPLES.iter().filter(|(p, _)| p.starts_with(&below)))
        .flat_map(|(_, l)| l.iter().copied())
        .collect()
}

fn dress(mut cmd: clap::Command, hide_service: bool) -> clap::Command {
    let heads = EXAMPLES
        .iter()
        .map(|(p, _)| p.split(' ').next().unwrap_or(p));
    let mut done = Vec::new();
    for path in EXAMPLES.iter().map(|(p, _)| *p).chain(heads) {
        if !done.contains(&path) {
            let text = format!("Examples:\n  {}", examples(path).join("\n  "));
            cmd = at(cmd, path, &|c| c.after_help(text.clone()));
            done.push(path);
        }
    }
    if hide_service {
        for path in SERVICE {
            cmd = at(cmd, path, &|c| c.hide(true));
        }
    }
    let template = template(&cmd);
    cmd.help_template(template)
}

/// `cmd` with `f` applied to the subcommand at `path` (words separated by spaces).
fn at(cmd: clap::Command, path: &str, f: &dyn Fn(clap::Command) -> clap::Command) -> clap::Command {
    let (head, rest) = path.split_once(' ').unwrap_or((path, ""));
    // In place, where clap's `mut_subcommand` would move the command to the end of the list.
    cmd.mut_subcommands(|c| match (c.get_name() == head, rest.is_empty()) {
        (false, _) => c,
        (true, true) => f(c),
        (true, false) => at(c, rest, f),
    })
}

/// The top-level help: the commands under [`GROUPS`]' headings, then the options.
fn template(cmd: &clap::Command) -> String {
    let about = |name: &str| {
        cmd.find_subcommand(name)
            .filter(|c| !c.is_hide_set())
            .map(|c| c.get_about().map(|a| a.to_string()).unwrap_or_default())
    };
    let width = GROUPS
        .iter()
        .flat_map(|(_, n)| n.iter())
        .map(|n| n.len())
        .max();
    let width = width.unwrap_or(0) + 2;
    let mut out = String::from("{about-with-newline}\n{usage-heading} {usage}\n");
    for (heading, names) in GROUPS {
        let shown: Vec<(&str, String)> = names
            .iter()
            .filter_map(|n| Some((*n, about(n).or_else(|| help(n))?)))
            .collect();
        if !shown.is_empty() {
            out.push_str(&format!("\n{heading}:\n"));
            for (name, about) in shown {
                out.push_str(&format!("  {name:<width$}{about}\n"));
            }
        }
    }
    out.push_str("\nOptions:\n{options}{after-help}");
    out
}

/// clap's own `help` command, which is not among the subcommands before the build.
fn help(name: &str) -> Option<String> {
    (name == "help").then(|| "Print this message or the help of the given subcommand(s)".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn visible(cmd: &clap::Command) -> Vec<String> {
        cmd.get_subcommands()
            .filter(|c| !c.is_hide_set())
            .map(|c| c.get_name().to_string())
            .collect()
    }

    #[test]
    fn every_command_is_in_one_group_and_quickstart_comes_first() {
        let grouped: Vec<&str> = GROUPS.iter().flat_map(|(_, n)| n.iter().copied()).collect();
        let mut cmd = reference();
        cmd.build();
        for name in visible(&cmd) {
            let n = grouped.iter().filter(|g| **g == name).count();
            assert_eq!(n, 1, "`{name}` is in {n} groups of the help");
        }
        let help = cmd.render_help().to_string();
        let first = help.find("quickstart").expect("quickstart listed");
        assert!(
            first < help.find("parity").expect("parity listed"),
            "{help}"
        );
        assert!(
            help.contains("Start here:") && help.contains("Options:"),
            "{help}"
        );
    }

    /// Every visible command shows an example, and every example parses as written.
    #[test]
    fn every_command_has_examples_that_parse() {
        fn walk(cmd: &clap::Command, path: &str, out: &mut Vec<String>) {
            for sub in cmd.get_subcommands().filter(|c| !c.is_hide_set()) {
                let p = format!("{path} {}", sub.get_name()).trim().to_string();
                if sub.get_name() != "help" {
                    out.push(p.clone());
                    walk(sub, &p, out);
                }
            }
        }
        let mut paths = Vec::new();
        walk(&reference(), "", &mut paths);
        for path in &paths {
            assert!(!examples(path).is_empty(), "`airloc {path}` has no example");
        }
        for (path, lines) in EXAMPLES {
            assert!(
                paths.iter().any(|p| p == path),
                "an example for no command: {path}"
            );
            for line in *lines {
                let words: Vec<&str> = line
                    .split(" | ")
                    .next()
                    .and_then(|l| l.split(" > ").next())
                    .unwrap_or(line)
                    .split_whitespace()
                    .collect();
                if let Err(e) = reference().try_get_matches_from(&words) {
                    panic!("`{line}` does not parse: {e}");
                }
            }
        }
    }

    #[test]
    fn a_build_without_the_service_hides_its_commands() {
        let mut cmd = dress(crate::Cli::command(), true);
        cmd.build();
        let help = cmd.render_help().to_string();
        let listed = |name: &str| {
            help.lines()
                .any(|l| l.trim_start().starts_with(&format!("{name} ")))
        };
        assert!(
            listed("locate") && !listed("serve") && !listed("request"),
            "{help}"
        );
        // Typed all the same, they parse and then say how to get them.
        assert!(
            cmd.try_get_matches_from(["airloc", "serve", "--db", "x", "--netvlad", "y"])
                .is_ok()
        );
    }
}
