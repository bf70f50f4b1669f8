//! The crates' dependency direction as README.md and docs/architecture.md state it matches
//! the workspace's manifests: every `psqd-*` dependency of a crate is a crate to its left in
//! the stated order, every crate is in the order, and crates on one floor do not depend on each
//! other.

use std::path::Path;

/// The order in the line "Dependencies point one way: `a ← b ← {c, d} ← e`." of `text`, as
/// floors from the bottom.
fn stated_floors(text: &str, file: &str) -> Vec<Vec<String>> {
    let line = text
        .lines()
        .find(|l| l.starts_with("Dependencies point one way:"))
        .unwrap_or_else(|| panic!("{file} states no dependency direction"));
    let order = line
        .split('`')
        .nth(1)
        .unwrap_or_else(|| panic!("{file}: the direction is not in backticks: {line}"));
    order
        .split('←')
        .map(|floor| {
            floor
                .trim()
                .trim_start_matches('{')
                .trim_end_matches('}')
                .split(',')
                .map(|c| c.trim().to_owned())
                .collect()
        })
        .collect()
}

/// The `psqd-*` crates a manifest depends on (normal dependencies only; tests may reach
/// anywhere).
fn psqd_dependencies(manifest: &str) -> Vec<String> {
    let table: toml::Table = toml::from_str(manifest).expect("a manifest parses");
    table
        .get("dependencies")
        .and_then(toml::Value::as_table)
        .map(|deps| {
            deps.keys()
                .filter_map(|k| k.strip_prefix("psqd-"))
                .filter(|k| !k.ends_with("testkit"))
                .map(str::to_owned)
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn the_stated_dependency_direction_is_the_manifests() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let read = |p: &str| {
        std::fs::read_to_string(root.join(p)).unwrap_or_else(|e| panic!("reading {p}: {e}"))
    };
    let readme = stated_floors(&read("README.md"), "README.md");
    let arch = stated_floors(&read("docs/architecture.md"), "docs/architecture.md");
    assert_eq!(
        readme, arch,
        "README.md and docs/architecture.md state different orders"
    );
    let floor_of = |c: &str| readme.iter().position(|f| f.iter().any(|x| x == c));
    // Every crate of the workspace but the test harness and the examples (a user's own code,
    // which may use any crate) is in the order.
    let workspace: toml::Table = toml::from_str(&read("Cargo.toml")).unwrap();
    let members: Vec<String> = workspace["workspace"]["members"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m.as_str().unwrap().to_owned())
        .filter(|m| m != "tests" && !m.ends_with("testkit") && !m.starts_with("examples/"))
        .collect();
    for m in &members {
        let manifest = read(&format!("{m}/Cargo.toml"));
        let name: toml::Table = toml::from_str(&manifest).unwrap();
        let crate_name = name["package"]["name"].as_str().unwrap();
        let short = crate_name.strip_prefix("psqd-").unwrap();
        let mine = floor_of(short)
            .unwrap_or_else(|| panic!("{crate_name} is not in the stated order {readme:?}"));
        for dep in psqd_dependencies(&manifest) {
            let theirs = floor_of(&dep)
                .unwrap_or_else(|| panic!("{crate_name} depends on psqd-{dep}, not in the order"));
            assert!(
                theirs < mine,
                "{crate_name} (floor {mine}) depends on psqd-{dep} (floor {theirs}): the stated \
                 order {readme:?} says it may not"
            );
        }
    }
    let stated: usize = readme.iter().map(Vec::len).sum();
    assert_eq!(
        stated,
        members.len(),
        "the order names {stated} crates, the workspace has {members:?}"
    );
}
