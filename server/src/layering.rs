//! The module graph of every crate of the workspace has no circles: a
//! test, not a convention.
//!
//! Two circles grew here unnoticed (`api::resource` -> `auth` ->
//! `dashboard` -> `api`, and `store` -> `auth` -> `error` -> `store`), and
//! a circle is what makes a module impossible to read, test or move on its
//! own. So this test reads every source file of each crate (the compute
//! library, the queue, the renderer, the server, the test harness), takes
//! the paths it names (`crate::x`, and inside a module with rooms of its
//! own, `api` of the server and `study` of the compute library, also
//! `super::x` and `crate::api::x`, with `{a, b}` groups), and fails on a
//! circle between a crate's top-level modules or between the submodules of
//! one of those rooms. Cargo refuses a circle between crates, so within
//! them is where one can grow. Comments and test code (a
//! `#[cfg(test)]` item, a `mod tests;` file) do not count: tests may reach
//! anywhere. It reads the text rather than the compiler's view, which is
//! enough for this crate's plain `use` style, and the first test below
//! holds the reader to a made-up tree with a circle in it.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// A module's name in the graph: `store`, or `api::jobs`.
type Node = String;

/// A source file: its path under `src/` and its text.
struct Source {
    path: PathBuf,
    text: String,
}

/// The code of a file without comments, string and char literals, and
/// test-only items; the `mod x;` names declared `#[cfg(test)]` go in
/// `test_mods`.
fn code_of(text: &str, test_mods: &mut BTreeSet<String>) -> String {
    let chars: Vec<char> = text.chars().collect();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    while i < chars.len() {
        let c = chars[i];
        let next = chars.get(i + 1).copied();
        if c == '/' && next == Some('/') {
            while i < chars.len() && chars[i] != '\n' {
                i += 1;
            }
        } else if c == '/' && next == Some('*') {
            i += 2;
            while i + 1 < chars.len() && !(chars[i] == '*' && chars[i + 1] == '/') {
                i += 1;
            }
            i += 2;
        } else if c == 'r' && (next == Some('#') || next == Some('"')) && !ident_before(&chars, i) {
            // A raw string: r"..." or r#"..."#.
            let mut hashes = 0;
            let mut j = i + 1;
            while chars.get(j) == Some(&'#') {
                hashes += 1;
                j += 1;
            }
            if chars.get(j) != Some(&'"') {
                out.push(c);
                i += 1;
                continue;
            }
            j += 1;
            loop {
                match chars.get(j) {
                    None => break,
                    Some('"') if (1..=hashes).all(|k| chars.get(j + k) == Some(&'#')) => {
                        j += 1 + hashes;
                        break;
                    }
                    _ => j += 1,
                }
            }
            out.push_str("\"\"");
            i = j;
        } else if c == '"' {
            i += 1;
            while i < chars.len() && chars[i] != '"' {
                i += if chars[i] == '\\' { 2 } else { 1 };
            }
            i += 1;
            out.push_str("\"\"");
        } else if c == '\'' {
            // A char literal ('x', '\n', '\u{7f}') or a lifetime ('a).
            let close = if next == Some('\\') {
                (i + 2..chars.len().min(i + 12)).find(|&j| chars[j] == '\'')
            } else if chars.get(i + 2) == Some(&'\'') {
                Some(i + 2)
            } else {
                None
            };
            match close {
                Some(j) => {
                    out.push_str("' '");
                    i = j + 1;
                }
                None => {
                    out.push(c);
                    i += 1;
                }
            }
        } else {
            out.push(c);
            i += 1;
        }
    }
    strip_test_items(&out, test_mods)
}

fn ident_before(chars: &[char], i: usize) -> bool {
    i > 0 && (chars[i - 1].is_alphanumeric() || chars[i - 1] == '_')
}

/// Drops every item that follows `#[cfg(test)]` (up to its `;` or its
/// closing brace), noting `mod x;` declarations.
fn strip_test_items(code: &str, test_mods: &mut BTreeSet<String>) -> String {
    const MARK: &str = "#[cfg(test)]";
    let mut out = String::with_capacity(code.len());
    let mut rest = code;
    while let Some(at) = rest.find(MARK) {
        out.push_str(&rest[..at]);
        let item = &rest[at + MARK.len()..];
        let mut depth = 0usize;
        let mut end = item.len();
        for (k, ch) in item.char_indices() {
            match ch {
                '{' => depth += 1,
                '}' => {
                    depth = depth.saturating_sub(1);
                    if depth == 0 {
                        end = k + 1;
                        break;
                    }
                }
                ';' if depth == 0 => {
                    end = k + 1;
                    break;
                }
                _ => {}
            }
        }
        let declaration = item[..end].trim();
        if let Some(name) = declaration
            .split_whitespace()
            .skip_while(|w| *w != "mod")
            .nth(1)
            .and_then(|n| n.strip_suffix(';'))
        {
            test_mods.insert(name.to_owned());
        }
        rest = &item[end..];
    }
    out.push_str(rest);
    out
}

/// The first-level names after each occurrence of `prefix` (`a` in
/// `prefix a::b`, `a` and `b` in `prefix {a, b::c}`).
fn names_after(code: &str, prefix: &str) -> Vec<String> {
    let mut names = Vec::new();
    let mut rest = code;
    while let Some(at) = rest.find(prefix) {
        let boundary = rest[..at]
            .chars()
            .next_back()
            .is_none_or(|c| !(c.is_alphanumeric() || c == '_'));
        rest = &rest[at + prefix.len()..];
        if !boundary {
            continue;
        }
        if let Some(group) = rest.strip_prefix('{') {
            let mut depth = 1usize;
            let mut item = String::new();
            let mut items = Vec::new();
            for ch in group.chars() {
                match ch {
                    '{' => depth += 1,
                    '}' => {
                        depth -= 1;
                        if depth == 0 {
                            break;
                        }
                    }
                    ',' if depth == 1 => items.push(std::mem::take(&mut item)),
                    _ if depth == 1 => item.push(ch),
                    _ => {}
                }
            }
            items.push(item);
            names.extend(items.iter().filter_map(|i| leading_ident(i.trim())));
        } else if let Some(name) = leading_ident(rest) {
            names.push(name);
        }
    }
    names
}

fn leading_ident(text: &str) -> Option<String> {
    let name: String = text
        .chars()
        .take_while(|c| c.is_alphanumeric() || *c == '_')
        .collect();
    (!name.is_empty() && name != "self").then_some(name)
}

/// The modules a file belongs to: its top-level module, and (under one of
/// the `rooms`, `api/` say) the room and its submodule.
fn owners(path: &Path, rooms: &[&str]) -> (Option<String>, Option<(String, String)>) {
    let parts: Vec<String> = path
        .iter()
        .map(|p| p.to_string_lossy().trim_end_matches(".rs").to_owned())
        .collect();
    let top = match parts.first().map(String::as_str) {
        None | Some("lib") | Some("main") => None,
        Some(top) => Some(top.to_owned()),
    };
    let room_child = match parts.as_slice() {
        [room, child, ..] if rooms.contains(&room.as_str()) && child != "mod" => {
            Some((room.clone(), child.clone()))
        }
        _ => None,
    };
    (top, room_child)
}

/// The dependency edges between top-level modules and between the
/// submodules of each room, test code left out.
fn edges(sources: &[Source], rooms: &[&str]) -> BTreeSet<(Node, Node)> {
    let mut test_mods = BTreeSet::new();
    let code: Vec<(&Path, String)> = sources
        .iter()
        .map(|s| (s.path.as_path(), code_of(&s.text, &mut test_mods)))
        .collect();
    let is_test = |path: &Path| {
        path.iter().any(|p| {
            let name = p.to_string_lossy();
            test_mods.contains(name.trim_end_matches(".rs"))
        })
    };
    let top_levels: BTreeSet<String> = code
        .iter()
        .filter_map(|(p, _)| owners(p, rooms).0)
        .collect();
    let children: BTreeSet<(String, String)> = code
        .iter()
        .filter_map(|(p, _)| owners(p, rooms).1)
        .collect();
    let mut edges = BTreeSet::new();
    for (path, code) in &code {
        if is_test(path) {
            continue;
        }
        let (top, room_child) = owners(path, rooms);
        if let Some(top) = &top {
            for name in names_after(code, "crate::") {
                if &name != top && top_levels.contains(&name) {
                    edges.insert((top.clone(), name));
                }
            }
        }
        if let Some((room, child)) = &room_child {
            let direct = path.components().count() == 2 || path.ends_with("mod.rs");
            let mut named = names_after(code, &format!("crate::{room}::"));
            if direct {
                named.extend(names_after(code, "super::"));
            }
            for name in named {
                if &name != child && children.contains(&(room.clone(), name.clone())) {
                    edges.insert((format!("{room}::{child}"), format!("{room}::{name}")));
                }
            }
        }
    }
    edges
}

/// A circle in the graph, as the path that closes it, if there is one.
fn circle(edges: &BTreeSet<(Node, Node)>) -> Option<Vec<Node>> {
    let mut next: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
    for (from, to) in edges {
        next.entry(from).or_default().push(to);
    }
    #[derive(Clone, Copy, PartialEq)]
    enum Mark {
        Open,
        Done,
    }
    fn visit<'a>(
        node: &'a str,
        next: &BTreeMap<&'a str, Vec<&'a str>>,
        marks: &mut BTreeMap<&'a str, Mark>,
        stack: &mut Vec<&'a str>,
    ) -> Option<Vec<String>> {
        match marks.get(node) {
            Some(Mark::Done) => return None,
            Some(Mark::Open) => {
                let from = stack.iter().position(|n| *n == node).unwrap_or(0);
                let mut path: Vec<String> = stack[from..].iter().map(|n| n.to_string()).collect();
                path.push(node.to_owned());
                return Some(path);
            }
            None => {}
        }
        marks.insert(node, Mark::Open);
        stack.push(node);
        for to in next.get(node).into_iter().flatten() {
            if let Some(path) = visit(to, next, marks, stack) {
                return Some(path);
            }
        }
        stack.pop();
        marks.insert(node, Mark::Done);
        None
    }
    let mut marks = BTreeMap::new();
    for node in next.keys() {
        if let Some(path) = visit(node, &next, &mut marks, &mut Vec::new()) {
            return Some(path);
        }
    }
    None
}

fn read_tree(root: &Path, dir: &Path, out: &mut Vec<Source>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .expect("a readable source directory")
        .map(|e| e.expect("a directory entry").path())
        .collect();
    entries.sort();
    for path in entries {
        if path.is_dir() {
            read_tree(root, &path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(Source {
                text: std::fs::read_to_string(&path).expect("a readable source file"),
                path: path.strip_prefix(root).expect("under src").to_path_buf(),
            });
        }
    }
}

#[test]
fn the_reader_finds_a_made_up_circle_and_ignores_comments_and_tests() {
    let source = |path: &str, text: &str| Source {
        path: PathBuf::from(path),
        text: text.to_owned(),
    };
    let tree = [
        source("a.rs", "use crate::b::Thing;\n// crate::c in a comment\n"),
        source(
            "b/mod.rs",
            "use crate::{c, a::x};\nfn f() { let s = \"crate::d\"; }\n",
        ),
        source(
            "c.rs",
            "//! [`crate::a`]\n#[cfg(test)]\nmod tests { use crate::a; }\n",
        ),
        source("d.rs", "#[cfg(test)]\nmod tests;\n"),
        source("d/tests.rs", "use crate::a;\n"),
        source("api/x.rs", "use super::{AppState, y::Y};\n"),
        source("api/y.rs", "use crate::api::x;\n"),
        source("study/spec.rs", "use super::work::Limits;\n"),
        source("study/work/mod.rs", "use crate::study::spec::Plan;\n"),
        source("study/work/unit.rs", "use super::Unit;\n"),
    ];
    let found = edges(&tree, &["api", "study"]);
    let expected: BTreeSet<(Node, Node)> = [
        ("a", "b"),
        ("b", "c"),
        ("b", "a"),
        ("api::x", "api::y"),
        ("api::y", "api::x"),
        ("study::spec", "study::work"),
        ("study::work", "study::spec"),
    ]
    .into_iter()
    .map(|(f, t)| (f.to_owned(), t.to_owned()))
    .collect();
    assert_eq!(found, expected);
    let path = circle(&found).expect("a circle");
    assert_eq!(path.first(), path.last());
    let acyclic: BTreeSet<(Node, Node)> = [("a", "b"), ("b", "c"), ("a", "c")]
        .into_iter()
        .map(|(f, t)| (f.to_owned(), t.to_owned()))
        .collect();
    assert_eq!(circle(&acyclic), None);
}

/// Each crate of the workspace, its source folder from the workspace
/// root, and the modules whose submodules are held to one way too.
const CRATES: [(&str, &[&str]); 5] = [
    (
        "worker/src",
        &["study", "simulate", "integrate", "model", "metric"],
    ),
    ("queue/src", &["store", "dispatch"]),
    ("render/src", &["plot", "export"]),
    ("server/src", &["api", "cli", "jobs"]),
    ("tests/postgres/src", &[]),
];

#[test]
fn every_crate_imports_one_way() {
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the workspace root");
    let mut circles = Vec::new();
    for (folder, rooms) in CRATES {
        let root = workspace.join(folder);
        let mut sources = Vec::new();
        read_tree(&root, &root, &mut sources);
        assert!(!sources.is_empty(), "no sources under {folder}");
        let found = edges(&sources, rooms);
        if let Some(path) = circle(&found) {
            circles.push(format!("{folder}: {}", path.join(" -> ")));
        }
        if folder == "server/src" {
            assert!(
                found.len() > 20,
                "the reader found only {} edges",
                found.len()
            );
        }
    }
    assert!(
        circles.is_empty(),
        "import circles:\n{}",
        circles.join("\n")
    );
}

/// The packages `Cargo.lock` says each package depends on, by name (a
/// workspace member's list includes its dev-dependencies).
fn locked_dependencies(lock: &str) -> BTreeMap<String, Vec<String>> {
    let mut graph = BTreeMap::new();
    for package in lock.split("[[package]]").skip(1) {
        let field = |key: &str| {
            package.lines().find_map(|line| {
                line.strip_prefix(key)
                    .and_then(|rest| rest.trim().strip_prefix('='))
                    .map(|value| value.trim().trim_matches('"').to_owned())
            })
        };
        let Some(name) = field("name ") else {
            continue;
        };
        let dependencies = package
            .split_once("dependencies = [")
            .map(|(_, rest)| rest.split(']').next().unwrap_or(""))
            .unwrap_or("")
            .split(',')
            .filter_map(|d| {
                d.trim()
                    .trim_matches('"')
                    .split(' ')
                    .next()
                    .map(str::to_owned)
            })
            .filter(|d| !d.is_empty())
            .collect();
        graph.insert(name, dependencies);
    }
    graph
}

/// Every package `root` pulls in, itself included.
fn closure(graph: &BTreeMap<String, Vec<String>>, root: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut stack = vec![root.to_owned()];
    while let Some(name) = stack.pop() {
        if seen.insert(name.clone()) {
            stack.extend(graph.get(&name).into_iter().flatten().cloned());
        }
    }
    seen
}

#[test]
fn the_queue_has_no_http_and_the_compute_library_no_io() {
    let lock_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../Cargo.lock");
    let lock = std::fs::read_to_string(lock_path).expect("Cargo.lock");
    let graph = locked_dependencies(&lock);
    let forbidden: [(&str, &[&str]); 4] = [
        ("chaoslab-queue", &["axum", "hyper", "tower", "tower-http"]),
        ("chaoslab-worker", &["tokio", "sqlx", "axum", "hyper"]),
        ("chaoslab-render", &["tokio", "sqlx", "axum", "hyper"]),
        ("chaoslab-test-postgres", &["axum", "hyper", "tower"]),
    ];
    for (package, names) in forbidden {
        let pulled = closure(&graph, package);
        assert!(pulled.len() > 5, "{package}: only {pulled:?} found");
        for name in names {
            assert!(!pulled.contains(*name), "{package} pulls in {name}");
        }
    }
    // The reader sees what the server does pull in.
    let server = closure(&graph, "chaoslab-server");
    assert!(server.contains("axum") && server.contains("chaoslab-queue"));
}

/// The longest non-test source file and function the code keeps to, and
/// the functions kept whole past it on purpose (`docs/architecture.md`,
/// "Sizes", says why).
const MAX_FILE_LINES: usize = 800;
const MAX_FN_LINES: usize = 120;
const LONG_FUNCTIONS: [(&str, &str); 2] = [
    ("server/src/api/openapi/components.rs", "job"),
    ("worker/src/integrate/lanes_dopri.rs", "step_dopri5_with"),
];

/// The functions of a rustfmt-formatted file outside its test module, as
/// (name, lines from the signature to the closing brace): a function's
/// closing brace stands alone at its signature's indentation.
fn function_lengths(text: &str) -> Vec<(String, usize)> {
    let lines: Vec<&str> = text.lines().collect();
    let end = lines
        .windows(2)
        .position(|w| w[0].trim() == "#[cfg(test)]" && w[1].trim_start().starts_with("mod tests"))
        .unwrap_or(lines.len());
    let mut found = Vec::new();
    for (start, line) in lines[..end].iter().enumerate() {
        let body = line.trim_start();
        let indent = &line[..line.len() - body.len()];
        let signature = body
            .trim_start_matches("pub(crate) ")
            .trim_start_matches("pub(super) ")
            .trim_start_matches("pub ")
            .trim_start_matches("const ")
            .trim_start_matches("async ");
        let Some(rest) = signature.strip_prefix("fn ") else {
            continue;
        };
        if body.trim_end().ends_with(';') {
            // A declaration (a trait's), no body.
            continue;
        }
        let name: String = rest
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect();
        let close = format!("{indent}}}");
        let Some(last) = lines[start..end].iter().position(|l| *l == close) else {
            continue;
        };
        found.push((name, last + 1));
    }
    found
}

#[test]
fn no_source_file_or_function_outgrows_its_size() {
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the workspace root");
    let mut over = Vec::new();
    let mut functions = 0;
    for (folder, _) in CRATES {
        let root = workspace.join(folder);
        let mut sources = Vec::new();
        read_tree(&root, &root, &mut sources);
        for source in &sources {
            let test_file = source.path.file_name().is_some_and(|n| n == "tests.rs")
                || source.path.components().any(|c| c.as_os_str() == "tests");
            if test_file {
                continue;
            }
            let file = format!("{folder}/{}", source.path.display());
            let lines = source.text.lines().count();
            if lines > MAX_FILE_LINES {
                over.push(format!("{file}: {lines} lines"));
            }
            for (name, length) in function_lengths(&source.text) {
                functions += 1;
                let kept = LONG_FUNCTIONS.contains(&(file.as_str(), name.as_str()));
                if length > MAX_FN_LINES && !kept {
                    over.push(format!("{file}: fn {name}, {length} lines"));
                }
            }
        }
    }
    assert!(
        functions > 1000,
        "the reader found only {functions} functions"
    );
    assert!(
        over.is_empty(),
        "over {MAX_FILE_LINES} lines a file or {MAX_FN_LINES} a function (cut it, or name it in docs/architecture.md, \"Sizes\", and LONG_FUNCTIONS):\n{}",
        over.join("\n")
    );
}

#[test]
fn the_size_reader_measures_a_function_to_its_closing_brace() {
    let text = "fn a() {\n    let x = 1;\n}\n\nimpl T {\n    pub fn b(&self) -> u8 {\n        if x {\n        }\n        2\n    }\n    fn c();\n}\n#[cfg(test)]\nmod tests {\n    fn long() {\n    }\n}\n";
    assert_eq!(
        function_lengths(text),
        vec![("a".to_owned(), 3), ("b".to_owned(), 5)]
    );
}
