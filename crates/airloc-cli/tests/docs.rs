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

/// Every `docs/<file>` the README, the crates' READMEs, the configs and the sources name, and
/// the spec they cite by name (REFERENCE.md, the paper), is in the repository; the spec is the
/// master copy's bytes (`docs/SHA256SUMS`).
#[test]
fn every_document_cited_is_in_the_repository() {
    use sha2::{Digest, Sha256};
    let root = workspace();
    let mut files = vec![root.join("README.md"), root.join("tests/README.md")];
    let mut stack = vec![root.join("crates"), root.join("configs")];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p
                .extension()
                .is_some_and(|x| x == "rs" || x == "md" || x == "toml")
            {
                files.push(p);
            }
        }
    }
    let mut cited = std::collections::BTreeSet::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap_or_default();
        if text.contains("REFERENCE.md") {
            cited.insert("docs/REFERENCE.md".to_string());
        }
        if text.contains("airloc-paper.tex") {
            cited.insert("docs/airloc-paper.tex".to_string());
        }
        for (i, _) in text.match_indices("docs/") {
            let name: String = text[i..]
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || "/._-".contains(*c))
                .collect();
            let name = name.trim_end_matches(['.', '/']).to_string();
            if name
                .rsplit('/')
                .next()
                .is_some_and(|leaf| leaf.contains('.'))
            {
                cited.insert(name);
            }
        }
    }
    assert!(
        cited.contains("docs/REFERENCE.md"),
        "nothing cites the spec?"
    );
    for name in &cited {
        assert!(
            root.join(name).is_file(),
            "{name} is cited but not in the repository"
        );
    }
    let sums = std::fs::read_to_string(root.join("docs/SHA256SUMS")).expect("docs/SHA256SUMS");
    let mut checked = 0;
    for line in sums.lines() {
        let (sum, name) = line.split_once("  ").expect("sha256sum's format");
        let bytes = std::fs::read(root.join("docs").join(name)).expect(name);
        let digest: String = Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        assert_eq!(digest, sum, "docs/{name} is not the master copy's bytes");
        checked += 1;
    }
    assert_eq!(checked, 2, "docs/SHA256SUMS lists the spec and the paper");
}

/// Every flag of every `airloc` command in the documentation's code blocks is one the command
/// shows in its help: the documents use the one vocabulary, not a hidden former name.
#[test]
fn every_flag_the_documents_use_is_in_its_commands_help() {
    let mut files = vec![
        workspace().join("README.md"),
        workspace().join("configs/README.md"),
    ];
    for dir in ["docs", "crates"] {
        for e in std::fs::read_dir(workspace().join(dir)).unwrap() {
            let p = e.unwrap().path();
            let readme = p.join("README.md");
            if readme.is_file() {
                files.push(readme);
            } else if p.extension().is_some_and(|x| x == "md")
                && !["CLI.md", "REFERENCE.md"].contains(&p.file_name().unwrap().to_str().unwrap())
            {
                files.push(p);
            }
        }
    }
    let mut helps = std::collections::HashMap::<String, String>::new();
    let mut checked = 0;
    for file in &files {
        let text = std::fs::read_to_string(file).unwrap();
        let mut fenced = false;
        let mut joined = String::new();
        let mut lines = Vec::new();
        for line in text.lines() {
            if line.trim_start().starts_with("```") {
                fenced = !fenced;
                continue;
            }
            if !fenced {
                continue;
            }
            let code = line.split(" #").next().unwrap_or("");
            joined.push_str(code.trim_end().trim_end_matches('\\'));
            joined.push(' ');
            if !code.trim_end().ends_with('\\') {
                lines.push(std::mem::take(&mut joined));
            }
        }
        for line in lines {
            let words: Vec<&str> = line.split_whitespace().collect();
            let Some(i) = words
                .iter()
                .position(|w| *w == "airloc" || w.ends_with("/airloc"))
            else {
                continue;
            };
            let sub: Vec<&str> = words[i + 1..]
                .iter()
                .take_while(|a| {
                    a.chars().all(|c| c.is_ascii_lowercase() || c == '-') && !a.starts_with('-')
                })
                .take(2)
                .copied()
                .collect();
            if sub.is_empty() {
                continue;
            }
            let key = sub.join(" ");
            let help = helps.entry(key.clone()).or_insert_with(|| {
                let mut args = sub.clone();
                args.push("--help");
                let o = airloc(&args);
                let mut h = String::from_utf8_lossy(&o.stdout).into_owned();
                if !o.status.success()
                    || (sub.len() == 2 && h.contains("Usage: airloc ") && !h.contains(&key))
                {
                    // The second word was an argument, not a subcommand.
                    h = String::from_utf8_lossy(&airloc(&[sub[0], "--help"]).stdout).into_owned();
                }
                h
            });
            for w in &words[i + 1..] {
                let flag = w
                    .trim_start_matches('[')
                    .split(['=', ']', ',', ')', '`'])
                    .next()
                    .unwrap_or("");
                if !flag.starts_with("--") || flag.len() < 3 {
                    continue;
                }
                let shown = help
                    .split_whitespace()
                    .any(|t| t.trim_end_matches(',') == flag);
                assert!(
                    shown,
                    "{}: `airloc {key}` is given {flag}, which its help does not show",
                    file.display()
                );
                checked += 1;
            }
        }
    }
    assert!(checked >= 50, "only {checked} flags found");
}
