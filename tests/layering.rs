//! The layering rule of README.md's "Layers" table, enforced: every `crate::` path in `src/`
//! must name a module its layer may import, and no file may use what its layer must not
//! (tokio, zenoh, clap, a clock, threads, …). The table in the README is the rule; this test
//! reads it, so the documentation and the check cannot drift apart.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// One row of the README's table.
#[derive(Debug)]
struct Layer {
    name: String,
    modules: Vec<String>,
    may_import: BTreeSet<String>,
    must_not_use: Vec<String>,
}

fn cells(line: &str) -> Vec<String> {
    line.trim()
        .trim_matches('|')
        .split('|')
        .map(|c| c.trim().replace('`', ""))
        .collect()
}

fn list(cell: &str) -> Vec<String> {
    cell.split(',')
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty() && s != "—")
        .collect()
}

/// The table under the README's `## Layers` heading.
fn layers() -> Vec<Layer> {
    let readme = std::fs::read_to_string(Path::new(ROOT).join("README.md")).unwrap();
    let section = readme
        .split("\n## Layers")
        .nth(1)
        .expect("README.md has a '## Layers' section");
    let rows: Vec<Vec<String>> = section
        .lines()
        .skip_while(|l| !l.starts_with('|'))
        .take_while(|l| l.starts_with('|'))
        .skip(2)
        .map(cells)
        .collect();
    assert!(rows.len() >= 4, "the Layers table has its rows");
    let names: Vec<String> = rows.iter().map(|r| r[0].clone()).collect();
    rows.into_iter()
        .map(|r| {
            let may: BTreeSet<String> = if r[2] == "all" {
                names.iter().cloned().collect()
            } else {
                list(&r[2]).into_iter().collect()
            };
            Layer {
                name: r[0].clone(),
                modules: list(&r[1]),
                may_import: may,
                must_not_use: list(&r[3]),
            }
        })
        .collect()
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The top-level module of a path relative to `src/` (`lidar` for `lidar/fit.rs`; `main.rs`
/// and `cli.rs` are the binary's own files).
fn module_of(rel: &Path) -> String {
    let first = rel
        .components()
        .next()
        .unwrap()
        .as_os_str()
        .to_string_lossy();
    if rel.components().count() == 1 && (first == "main.rs" || first == "cli.rs") {
        return first.to_string();
    }
    first.trim_end_matches(".rs").to_string()
}

/// The code of a file without comments and string literals' contents (so prose that mentions
/// `tokio` or `crate::msg` is not an import).
fn code_only(src: &str) -> String {
    let mut out = String::with_capacity(src.len());
    for line in src.lines() {
        let mut in_str = false;
        let mut prev = ' ';
        let mut kept = String::new();
        for (i, c) in line.char_indices() {
            if !in_str && c == '/' && line[i..].starts_with("//") {
                break;
            }
            if c == '"' && prev != '\\' {
                in_str = !in_str;
            }
            if !in_str {
                kept.push(c);
            }
            prev = c;
        }
        out.push_str(&kept);
        out.push('\n');
    }
    out
}

/// Every top-level module named by a `crate::` path, including `use crate::{a::X, b}` groups.
fn crate_imports(code: &str) -> BTreeSet<String> {
    let mut found = BTreeSet::new();
    let ident = |s: &str| -> String {
        s.chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect()
    };
    for (i, _) in code.match_indices("crate::") {
        let before = code[..i].chars().last().unwrap_or(' ');
        if before.is_alphanumeric() || before == '_' {
            continue; // e.g. `lidar_ins_crate::`
        }
        let rest = &code[i + "crate::".len()..];
        if let Some(group) = rest.strip_prefix('{') {
            let body: String = group.chars().take_while(|c| *c != ';').collect();
            let mut depth = 0;
            let mut start = true;
            for (j, c) in body.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' => depth -= 1,
                    ',' if depth == 0 => start = true,
                    c if start && (c.is_alphanumeric() || c == '_') => {
                        found.insert(ident(&body[j..]));
                        start = false;
                    }
                    _ => {}
                }
                if depth < 0 {
                    break;
                }
            }
        } else {
            found.insert(ident(rest));
        }
    }
    found.retain(|m| !m.is_empty() && m != "self");
    found
}

/// Does the code use `what` (a crate such as `tokio`, or a path such as `std::time::Instant`)?
fn uses(code: &str, what: &str) -> bool {
    let starts_path = |i: usize| {
        let before = code[..i].chars().last().unwrap_or(' ');
        !(before.is_alphanumeric() || before == '_' || before == ':')
    };
    let direct = [format!("{what}::"), format!("{what};"), format!("{what})")]
        .iter()
        .any(|n| code.match_indices(n.as_str()).any(|(i, _)| starts_path(i)));
    // `use std::time::{Duration, Instant}`: the last segment inside a group
    let grouped = what.rsplit_once("::").is_some_and(|(path, item)| {
        code.match_indices(&format!("{path}::{{")).any(|(i, _)| {
            let group: String = code[i..].chars().take_while(|c| *c != '}').collect();
            starts_path(i)
                && group
                    .split(|c: char| !(c.is_alphanumeric() || c == '_'))
                    .any(|w| w == item)
        })
    });
    direct || grouped
}

/// What is wrong with the code of `rel` (a path under `src/`) by the table.
fn violations(rel: &Path, code: &str, layers: &[Layer]) -> Vec<String> {
    let layer_of: BTreeMap<&str, &Layer> = layers
        .iter()
        .flat_map(|l| l.modules.iter().map(move |m| (m.as_str(), l)))
        .collect();
    let m = module_of(rel);
    let Some(layer) = layer_of.get(m.as_str()) else {
        return vec![format!(
            "module '{m}' is in no layer of README.md's Layers table"
        )];
    };
    let code = code_only(code);
    let mut bad = Vec::new();
    for imp in crate_imports(&code) {
        // a crate-root item that is no module (e.g. a macro) has no layer
        if let Some(target) = layer_of.get(imp.as_str()) {
            if !layer.may_import.contains(&target.name) {
                bad.push(format!(
                    "the {} layer may not import crate::{imp} (layer {})",
                    layer.name, target.name
                ));
            }
        }
    }
    for w in &layer.must_not_use {
        if uses(&code, w) {
            bad.push(format!("the {} layer must not use {w}", layer.name));
        }
    }
    bad
}

#[test]
fn every_import_follows_the_layers_table() {
    let layers = layers();
    let src = Path::new(ROOT).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    assert!(files.len() > 50, "found the sources ({})", files.len());
    let mut bad = Vec::new();
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        if rel == Path::new("lib.rs") {
            continue;
        }
        let code = std::fs::read_to_string(f).unwrap();
        for v in violations(rel, &code, &layers) {
            bad.push(format!("src/{}: {v}", rel.display()));
        }
    }
    assert!(
        bad.is_empty(),
        "layering violations:\n  {}",
        bad.join("\n  ")
    );
}

#[test]
fn the_checker_catches_each_kind_of_violation() {
    let layers = layers();
    let cases = [
        (
            "map/bad.rs",
            "use crate::msg::MapUpdate;",
            "may not import crate::msg",
        ),
        (
            "lidar/bad.rs",
            "use crate::{conventions::Vec3, service::Ctx};",
            "may not import crate::service",
        ),
        (
            "fusion/bad.rs",
            "fn f() { let t = std::time::Instant::now(); }",
            "must not use std::time::Instant",
        ),
        (
            "sim/bad.rs",
            "use std::time::{Duration, Instant};",
            "must not use std::time::Instant",
        ),
        (
            "eval/bad.rs",
            "fn f() { std::thread::spawn(|| ()); }",
            "must not use std::thread",
        ),
        (
            "replay/bad.rs",
            "#[derive(clap::ValueEnum)] enum A { B }",
            "must not use clap",
        ),
        (
            "msg/bad.rs",
            "use tokio::sync::watch;",
            "must not use tokio",
        ),
        (
            "service/bad.rs",
            "use crate::app::run;",
            "may not import crate::app",
        ),
        ("newthing.rs", "pub fn f() {}", "is in no layer"),
    ];
    for (rel, code, expect) in cases {
        let v = violations(Path::new(rel), code, &layers);
        assert!(
            v.iter().any(|m| m.contains(expect)),
            "{rel}: expected '{expect}', got {v:?}"
        );
    }
    // prose and strings are not code; the app may use what the core may not
    let prose = "//! tokio and crate::msg are named here\nfn f() { let s = \"std::thread\"; }";
    assert!(violations(Path::new("map/ok.rs"), prose, &layers).is_empty());
    let app = "use crate::service::Ctx; fn f() { let t = std::time::Instant::now(); }";
    assert!(violations(Path::new("app/ok.rs"), app, &layers).is_empty());
}
