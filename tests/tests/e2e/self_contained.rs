//! The repository stands on its own: no file in it refers to a path outside it — to the
//! design notes the project started from, or to any `../` directory beside the checkout.

use std::path::{Path, PathBuf};

/// Text files of the repository, skipping build output, git's own files and virtual envs.
fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let path = entry.expect("a directory entry").path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if path.is_dir() {
            if !matches!(name, "target" | ".git" | ".venv" | "runs" | "__pycache__") {
                files(&path, out);
            }
        } else {
            out.push(path);
        }
    }
}

#[test]
fn no_file_refers_to_a_path_outside_the_repository() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut all = Vec::new();
    files(&root, &mut all);
    assert!(
        all.len() > 50,
        "walked only {} files from {}",
        all.len(),
        root.display()
    );
    // Spelled in pieces so this file does not match itself.
    let outside = [
        ["../", "shared"].concat(),
        ["DESIGN", ".md"].concat(),
        ["STYLE", ".md"].concat(),
        ["FINDINGS", ".md"].concat(),
    ];
    let mut found = Vec::new();
    for path in &all {
        let Ok(text) = std::fs::read_to_string(path) else {
            continue; // not UTF-8: a binary file
        };
        for (n, line) in text.lines().enumerate() {
            if outside.iter().any(|p| line.contains(p.as_str())) {
                found.push(format!("{}:{}: {}", path.display(), n + 1, line.trim()));
            }
        }
    }
    assert!(
        found.is_empty(),
        "references outside the repository:\n{}",
        found.join("\n")
    );
}

/// Whether `line` names a work item by number (the word, then a number or `#` and a number).
fn names_an_issue(line: &str) -> bool {
    let lower = line.to_lowercase();
    let word = ["iss", "ue"].concat(); // in pieces, so this file does not match itself
    lower.match_indices(&word).any(|(i, w)| {
        let rest = lower[i + w.len()..].trim_start_matches([' ', '#']);
        rest.starts_with(|c: char| c.is_ascii_digit())
    })
}

#[test]
fn no_file_speaks_of_work_items_by_number() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut all = Vec::new();
    files(&root, &mut all);
    assert!(names_an_issue(&["see iss", "ue 4"].concat()));
    assert!(names_an_issue(&["(Iss", "ue #12)"].concat()));
    assert!(!names_an_issue("a known issue with the wake-up, 4 actors"));
    let mut found = Vec::new();
    for path in &all {
        let Ok(text) = std::fs::read_to_string(path) else {
            continue;
        };
        for (n, line) in text.lines().enumerate() {
            if names_an_issue(line) {
                found.push(format!("{}:{}: {}", path.display(), n + 1, line.trim()));
            }
        }
    }
    assert!(
        found.is_empty(),
        "code, configs and docs speak of the code, not of work items:\n{}",
        found.join("\n")
    );
}
