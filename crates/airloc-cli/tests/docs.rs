//! The documentation stays true: every `airloc` subcommand the README names exists, and
//! docs/CLI.md is what the binary prints as its reference.

use std::path::PathBuf;
mod common;
use common::airloc;

fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `airloc <word> [<word>]` in the README's code: fenced blocks and inline `code` spans.
fn readme_commands() -> Vec<Vec<String>> {
    let readme = std::fs::read_to_string(workspace().join("README.md")).expect("README.md");
    let mut code = Vec::new();
    let mut fenced = false;
    for line in readme.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced {
            code.push(line.to_string());
        } else {
            code.extend(line.split('`').skip(1).step_by(2).map(str::to_string));
        }
    }
    let mut found = Vec::new();
    for line in code {
        let words: Vec<&str> = line.split_whitespace().collect();
        for (i, w) in words.iter().enumerate() {
            let starts = *w == "airloc" || (*w == "--" && i > 0 && words[i - 1] == "airloc-cli");
            if !starts {
                continue;
            }
            let rest: Vec<String> = words[i + 1..]
                .iter()
                .take_while(|a| {
                    !a.starts_with('-') && a.chars().all(|c| c.is_ascii_lowercase() || c == '-')
                })
                .take(2)
                .map(|a| a.to_string())
                .collect();
            if !rest.is_empty() {
                found.push(rest);
            }
        }
    }
    found
}

#[test]
fn every_subcommand_the_readme_names_exists() {
    let commands = readme_commands();
    assert!(
        commands.len() >= 10,
        "the README names {} commands",
        commands.len()
    );
    for words in commands {
        // The first word must be a subcommand; a second word is checked when the first has
        // subcommands of its own.
        let first = airloc(&[&words[0], "--help"]);
        assert!(
            first.status.success(),
            "README names `airloc {}`, which does not exist: {}",
            words[0],
            String::from_utf8_lossy(&first.stderr)
        );
        let help = String::from_utf8_lossy(&first.stdout);
        if help.contains("Commands:") && words.len() > 1 {
            let o = airloc(&[&words[0], &words[1], "--help"]);
            assert!(
                o.status.success(),
                "README names `airloc {} {}`, which does not exist",
                words[0],
                words[1]
            );
        }
    }
}

#[test]
fn cli_reference_is_current() {
    let o = airloc(&["cli-reference"]);
    assert!(o.status.success());
    let printed = String::from_utf8(o.stdout).expect("utf-8");
    let file = std::fs::read_to_string(workspace().join("docs/CLI.md")).unwrap_or_default();
    assert!(
        printed == file,
        "docs/CLI.md is out of date: run `cargo run --release -p airloc-cli -- cli-reference > docs/CLI.md`"
    );
    for sub in [
        "extract",
        "locate",
        "eval",
        "train",
        "quickstart",
        "db build",
        "netvlad init",
    ] {
        assert!(
            file.contains(&format!("## `airloc {sub}`")),
            "docs/CLI.md lacks {sub}"
        );
    }
}
