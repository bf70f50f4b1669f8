//! RESULTS.md's headline table is exactly what `coordinator results-table` prints from the
//! committed `results/*.jsonl`, so the table cannot drift from the raw data.

use std::path::Path;
use std::process::Command;

#[test]
fn the_headline_table_in_results_md_is_the_commands_output() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the workspace root");
    let out = Command::new(env!("CARGO_BIN_EXE_coordinator"))
        .arg("results-table")
        .arg("--dir")
        .arg(root.join("results"))
        .output()
        .expect("coordinator starts");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let table = String::from_utf8(out.stdout).expect("UTF-8");
    let doc = std::fs::read_to_string(root.join("RESULTS.md")).expect("RESULTS.md");
    let block = psqd_analysis::headline::marked_block(&doc)
        .expect("RESULTS.md has <!-- headline:begin --> and <!-- headline:end -->");
    assert_eq!(
        block, table,
        "RESULTS.md's headline table is not `coordinator results-table`'s output; regenerate \
         it between the markers"
    );
}
