//! The documentation stays true to the tree: every relative link in the README and `docs/`
//! resolves (file and heading), and every `mopo-rex …` command line they show parses with the
//! binary's own argument parser.
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use clap::Parser;
use clap::error::ErrorKind;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The Markdown files a reader follows: the README, the changelog, the peers' README and every
/// page under `docs/`.
fn pages() -> Vec<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let mut entries: Vec<_> = std::fs::read_dir(dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .map(|e| e.expect("dir entry").path())
            .collect();
        entries.sort();
        for p in entries {
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|x| x == "md") {
                out.push(p);
            }
        }
    }
    let r = root();
    let mut out = vec![r.join("README.md"), r.join("CHANGELOG.md")];
    let peers = r.join("benches/peers/README.md");
    if peers.exists() {
        out.push(peers);
    }
    walk(&r.join("docs"), &mut out);
    out
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The page without its fenced code blocks, and the lines of those blocks (indented blocks
/// included) apart.
fn split_code(text: &str) -> (String, Vec<String>) {
    let (mut prose, mut code) = (String::new(), Vec::new());
    let mut fenced = false;
    let mut prev_blank = true;
    let mut indented = false;
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced {
            code.push(line.to_string());
            continue;
        }
        // An indented block starts after a blank line and goes on while lines stay indented.
        let is_indented = line.starts_with("    ") && !line.trim().is_empty();
        indented = is_indented && (indented || prev_blank);
        if indented {
            code.push(line.to_string());
        } else {
            prose.push_str(line);
            prose.push('\n');
        }
        prev_blank = line.trim().is_empty();
    }
    (prose, code)
}

/// The contents of the inline code spans of `prose`, and `prose` with them blanked.
fn split_inline(prose: &str) -> (String, Vec<String>) {
    let mut spans = Vec::new();
    let mut out = String::new();
    let mut rest = prose;
    while let Some(i) = rest.find('`') {
        out.push_str(&rest[..i]);
        let after = &rest[i + 1..];
        match after.find('`') {
            Some(j) => {
                spans.push(after[..j].to_string());
                rest = &after[j + 1..];
            }
            None => {
                rest = after;
            }
        }
    }
    out.push_str(rest);
    (out, spans)
}

/// GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens.
fn slug(heading: &str) -> String {
    heading
        .trim()
        .to_lowercase()
        .chars()
        .filter(|c| c.is_alphanumeric() || *c == ' ' || *c == '-' || *c == '_')
        .map(|c| if c == ' ' { '-' } else { c })
        .collect()
}

fn anchors(page: &Path) -> BTreeSet<String> {
    let (prose, _) = split_code(&read(page));
    prose
        .lines()
        .filter(|l| l.starts_with('#'))
        .map(|l| slug(&split_inline(l.trim_start_matches('#')).0))
        .collect()
}

/// Every `](target)` of the prose, code left out.
fn links(prose: &str) -> Vec<String> {
    let (text, _) = split_inline(prose);
    let mut out = Vec::new();
    let mut rest = text.as_str();
    while let Some(i) = rest.find("](") {
        let after = &rest[i + 2..];
        let end = after.find(')').unwrap_or(after.len());
        out.push(after[..end].trim().to_string());
        rest = &after[end..];
    }
    out
}

#[test]
fn every_relative_link_in_the_docs_resolves() {
    let mut broken = Vec::new();
    for page in pages() {
        let (prose, _) = split_code(&read(&page));
        for target in links(&prose) {
            if target.contains("://") || target.starts_with("mailto:") {
                continue;
            }
            let (file, anchor) = match target.split_once('#') {
                Some((f, a)) => (f, Some(a)),
                None => (target.as_str(), None),
            };
            let dest = if file.is_empty() {
                page.clone()
            } else {
                page.parent().expect("page dir").join(file)
            };
            if !dest.exists() {
                broken.push(format!("{}: {target} (no such file)", page.display()));
                continue;
            }
            if let Some(a) = anchor
                && dest.extension().is_some_and(|x| x == "md")
                && !anchors(&dest).contains(a)
            {
                broken.push(format!("{}: {target} (no such heading)", page.display()));
            }
        }
    }
    assert!(broken.is_empty(), "broken links:\n{}", broken.join("\n"));
}

/// Splits a shell line into words: whitespace apart, '…' and "…" quoting, a trailing `# …`
/// comment dropped.
fn words(line: &str) -> Vec<String> {
    let (mut out, mut cur, mut quote, mut any) = (Vec::new(), String::new(), None, false);
    for c in line.chars() {
        match (quote, c) {
            (Some(q), c) if c == q => quote = None,
            (Some(_), c) => cur.push(c),
            (None, '\'' | '"') => {
                quote = Some(c);
                any = true;
            }
            (None, '#') if !any && cur.is_empty() => break,
            (None, c) if c.is_whitespace() => {
                if any || !cur.is_empty() {
                    out.push(std::mem::take(&mut cur));
                }
                any = false;
            }
            (None, c) => {
                cur.push(c);
                any = true;
            }
        }
    }
    if any || !cur.is_empty() {
        out.push(cur);
    }
    out
}

#[test]
fn every_command_line_the_docs_show_parses() {
    let mut failed = Vec::new();
    let mut checked = 0;
    for page in pages() {
        let (prose, code) = split_code(&read(&page));
        let (_, spans) = split_inline(&prose);
        let lines = code.iter().chain(spans.iter()).map(|l| l.trim());
        for line in lines.filter(|l| l.starts_with("mopo-rex ")) {
            checked += 1;
            let argv = words(line);
            if let Err(e) = mopo_rex::cli::Cli::try_parse_from(&argv)
                && !matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion)
            {
                failed.push(format!("{}: `{line}`\n{e}", page.display()));
            }
        }
    }
    assert!(
        checked >= 20,
        "only {checked} command lines found in the docs"
    );
    assert!(
        failed.is_empty(),
        "command lines that do not parse:\n{}",
        failed.join("\n")
    );
}

#[test]
fn the_word_splitter_keeps_quotes_and_drops_comments() {
    assert_eq!(
        words("mopo-rex report runs --out 'a b'  # the report"),
        ["mopo-rex", "report", "runs", "--out", "a b"]
    );
    assert_eq!(words(r#"x "" y"#), ["x", "", "y"]);
}

#[test]
fn headings_become_github_anchors() {
    assert_eq!(slug("3. Dynamics ensemble"), "3-dynamics-ensemble");
    assert_eq!(
        slug("Intel Xeon, AVX-512 (2 cores)"),
        "intel-xeon-avx-512-2-cores"
    );
}
