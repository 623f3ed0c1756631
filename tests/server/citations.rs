//! Every repository path the code and the documents cite exists.
//!
//! Comments, doc comments, strings and Markdown send readers to files
//! ("see the examples folder", "the equations are in the model document,
//! section 4"), and a file that was renamed or never written turns such a
//! pointer into a dead end. This test reads every text file of the
//! repository and resolves, from the repository's root, every token that
//! starts with one of its top-level directories and every token naming a
//! Markdown file; a cited section number (`§4`, `section 4`) must be a
//! numbered heading of the document it names. It needs no server: it only
//! lives in this binary so that it costs no binary of its own.

use std::path::{Path, PathBuf};

/// The directories a citation is recognised by (the repository's own).
const ROOTS: &[&str] = &[
    ".ci/",
    "docs/",
    "examples/",
    "migrations/",
    "openapi/",
    "queue/",
    "render/",
    "scripts/",
    "server/",
    "tests/",
    "worker/",
];

/// Never scanned: build output, history, installed packages (and what
/// `pip install ./clients/python` and pytest leave in the source tree).
const SKIPPED_DIRECTORIES: &[&str] = &[
    "target",
    ".git",
    "node_modules",
    "build",
    "chaoslab_client.egg-info",
    "__pycache__",
    ".pytest_cache",
];

/// Files that name paths without citing them: ignore lists (whose entries
/// need not exist) and this test, whose strings are about citations.
const SKIPPED_FILES: &[&str] = &[".gitignore", ".dockerignore", "citations.rs"];

/// Where a file cited by an applied migration has moved. A migration's
/// text is frozen once released (sqlx refuses a database whose applied
/// migration's checksum changed), so its comments keep the paths of their
/// day; each such path must be listed here with where it went, and that
/// must exist.
const MOVED_SINCE_A_MIGRATION: &[(&str, &str)] =
    &[("server/src/instance.rs", "queue/src/instance.rs")];

fn repository() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .canonicalize()
        .expect("the repository root")
}

fn is_path_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.' | '/')
}

/// Every UTF-8 file under `dir`, with its path relative to the root.
fn text_files(root: &Path, dir: &Path, out: &mut Vec<(String, String)>) {
    for entry in std::fs::read_dir(dir).expect("readable directory") {
        let entry = entry.expect("directory entry");
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if path.is_dir() {
            if !SKIPPED_DIRECTORIES.contains(&name.as_str()) {
                text_files(root, &path, out);
            }
        } else if SKIPPED_FILES.contains(&name.as_str()) {
            continue;
        } else if let Ok(text) = std::fs::read_to_string(&path) {
            let relative = path
                .strip_prefix(root)
                .expect("under the root")
                .to_string_lossy()
                .into_owned();
            out.push((relative, text));
        }
    }
}

/// The path-like token that starts at byte `start` of `text`, without
/// the punctuation that ends a sentence.
fn token_at(text: &str, start: usize) -> &str {
    let end = text[start..]
        .char_indices()
        .find(|&(_, c)| !is_path_char(c))
        .map_or(text.len(), |(i, _)| start + i);
    text[start..end].trim_end_matches(['.', ','])
}

/// Citations in `text`: (byte offset of the token's end, token).
fn citations(text: &str) -> Vec<(usize, &str)> {
    let mut found = Vec::new();
    let starts_token =
        |i: usize| i == 0 || !text[..i].chars().next_back().is_some_and(is_path_char);
    for root in ROOTS {
        for (i, _) in text.match_indices(root) {
            if starts_token(i) {
                let token = token_at(text, i);
                found.push((i + token.len(), token));
            }
        }
    }
    // Markdown files named without one of the roots (`README.md`, or a
    // document cited by its bare name).
    for (i, _) in text.match_indices(".md") {
        let after = text[i + 3..].chars().next();
        if after.is_some_and(|c| c.is_ascii_alphanumeric() || c == '_') {
            continue;
        }
        let start = text[..i]
            .char_indices()
            .rev()
            .find(|&(_, c)| !is_path_char(c))
            .map_or(0, |(j, c)| j + c.len_utf8());
        let token = &text[start..i + 3];
        if !token.is_empty() && !ROOTS.iter().any(|root| token.starts_with(root)) {
            found.push((i + 3, token));
        }
    }
    found
}

/// Section numbers cited right after a document's name: `§4`, `section 4`,
/// `sections 2 to 4`.
fn cited_sections(after: &str) -> Vec<u32> {
    let after = after.trim_start_matches(['`', ')', ' ']);
    let rest = ["§", "sections ", "section "]
        .iter()
        .find_map(|prefix| after.strip_prefix(prefix));
    let Some(rest) = rest else {
        return Vec::new();
    };
    let number = |s: &str| -> Option<(u32, usize)> {
        let digits: String = s.chars().take_while(char::is_ascii_digit).collect();
        digits.parse().ok().map(|n| (n, digits.len()))
    };
    let mut sections = Vec::new();
    if let Some((first, len)) = number(rest) {
        sections.push(first);
        let tail = &rest[len..];
        if let Some(more) = [" to ", " and ", "-"]
            .iter()
            .find_map(|joiner| tail.strip_prefix(joiner))
            && let Some((last, _)) = number(more)
        {
            sections.push(last);
        }
    }
    sections
}

/// The numbers of a Markdown document's numbered headings (`## 4. ...`).
fn numbered_headings(markdown: &str) -> Vec<u32> {
    markdown
        .lines()
        .filter_map(|line| line.strip_prefix('#'))
        .filter_map(|line| {
            let line = line.trim_start_matches('#').trim_start();
            let digits: String = line.chars().take_while(char::is_ascii_digit).collect();
            line[digits.len()..]
                .starts_with(". ")
                .then(|| digits.parse().ok())
                .flatten()
        })
        .collect()
}

#[test]
fn every_cited_path_and_section_exists() {
    let root = repository();
    let mut files = Vec::new();
    text_files(&root, &root, &mut files);
    assert!(
        files.iter().any(|(path, _)| path == "README.md"),
        "the scan did not reach the repository's files"
    );
    let mut broken = Vec::new();
    let mut checked = 0;
    for (file, text) in &files {
        for (end, token) in citations(text) {
            checked += 1;
            let mut target = root.join(token);
            if file.starts_with("migrations/")
                && let Some((_, now)) = MOVED_SINCE_A_MIGRATION
                    .iter()
                    .find(|(old, _)| *old == token)
            {
                target = root.join(now);
            }
            if !target.exists() {
                broken.push(format!("{file}: `{token}` does not exist"));
                continue;
            }
            if token.ends_with(".md") {
                let sections = cited_sections(&text[end..]);
                if sections.is_empty() {
                    continue;
                }
                let document = std::fs::read_to_string(&target).expect("readable document");
                let headings = numbered_headings(&document);
                for section in sections {
                    if !headings.contains(&section) {
                        broken.push(format!(
                            "{file}: `{token}` has no section {section} (its numbered headings: {headings:?})"
                        ));
                    }
                }
            }
        }
    }
    assert!(
        checked > 50,
        "only {checked} citations found: is the scan right?"
    );
    assert!(broken.is_empty(), "dead citations:\n{}", broken.join("\n"));
}

#[test]
fn the_scanner_finds_and_resolves_what_it_should() {
    let text = "see docs/BENCHMARKS.md. Also README.md §2, and no xdocs/ or a.mdx";
    let found: Vec<&str> = citations(text).into_iter().map(|(_, t)| t).collect();
    assert_eq!(found, ["docs/BENCHMARKS.md", "README.md"]);
    assert_eq!(cited_sections(" §2, and"), [2]);
    assert_eq!(cited_sections("` sections 2 to 4)"), [2, 4]);
    assert_eq!(cited_sections(" is long"), Vec::<u32>::new());
    assert_eq!(
        numbered_headings("# Title\n## 1. One\n### 1.2 sub\n## 4. Four\n## Notes"),
        [1, 4]
    );
}
