//! `metrics.jsonl`: one status object per line ([`status_json`]), appended once a second. Each line goes out in
//! one `write` call, so a crash can only cut the last line short; opening the file again trims
//! such a torn tail before appending, and [`read`] skips one if it is still there.

use psqd_proto::v1 as pb;
use serde_json::{Value, json};
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// The metrics file's name in a run directory.
pub const FILE: &str = "metrics.jsonl";

/// The metrics file of a run, open for appending.
#[derive(Debug)]
pub struct MetricsLog {
    file: File,
    path: PathBuf,
    /// A write failed (disk full, …); said once, then the run goes on without metrics lines.
    failed: bool,
}

impl MetricsLog {
    /// Opens (or creates) `path` for appending, first cutting off a torn last line.
    pub fn open(path: &Path) -> std::io::Result<Self> {
        let mut file = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(path)?;
        let len = file.metadata()?.len();
        if len > 0 {
            // Find the last newline from the end, a block at a time.
            let mut end = len;
            let mut keep = 0;
            let mut block = vec![0u8; 4096];
            'search: while end > 0 {
                let start = end.saturating_sub(block.len() as u64);
                let chunk = &mut block[..(end - start) as usize];
                file.seek(SeekFrom::Start(start))?;
                file.read_exact(chunk)?;
                if let Some(i) = chunk.iter().rposition(|&b| b == b'\n') {
                    keep = start + i as u64 + 1;
                    break 'search;
                }
                end = start;
            }
            if keep < len {
                tracing::warn!(path = %path.display(), bytes = len - keep, "cut a torn last metrics line");
                file.set_len(keep)?;
            }
        }
        Ok(Self {
            file,
            path: path.to_owned(),
            failed: false,
        })
    }

    /// Appends one line (`line` without its newline), whole.
    pub fn append(&mut self, line: &str) {
        if self.failed {
            return;
        }
        let mut bytes = Vec::with_capacity(line.len() + 1);
        bytes.extend_from_slice(line.as_bytes());
        bytes.push(b'\n');
        if let Err(e) = self.file.write_all(&bytes) {
            tracing::warn!(path = %self.path.display(), error = %e, "cannot write metrics; going on without them");
            self.failed = true;
        }
    }
}

/// The objects of a metrics file, in order. A torn last line (no newline, or not JSON) is left
/// out; a bad line anywhere else is an error.
pub fn read(path: &Path) -> std::io::Result<Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(path)?;
    let mut lines: Vec<&str> = text.split_inclusive('\n').collect();
    let torn = lines.last().is_some_and(|l| {
        !l.ends_with('\n') || serde_json::from_str::<serde_json::Value>(l).is_err()
    });
    if torn {
        lines.pop();
    }
    lines
        .into_iter()
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| {
                std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    format!("{} line {}: {e}", path.display(), i + 1),
                )
            })
        })
        .collect()
}

/// A status as one JSON object (metrics.jsonl, `coordinator status --json`).
pub fn status_json(s: &pb::RunStatus) -> Value {
    json!({
        "run_id": s.run_id,
        "phase": s.phase_name,
        "level": s.level,
        "wall_seconds": s.wall_seconds,
        "env_steps_per_sec": s.env_steps_per_sec,
        "learner_updates_per_sec": s.learner_updates_per_sec,
        "replay_size": s.replay_size,
        "weights_version": s.weights_version,
        "phase_eta_seconds": s.phase_eta_seconds,
        "run_dir": s.run_dir,
        "subtasks": s.subtasks.iter().map(|t| json!({
            "name": t.name, "priority": t.priority, "epsilon": t.epsilon, "env_steps": t.env_steps,
            "updates": t.updates, "loss": t.loss, "last_eval_return": t.last_eval_return, "frozen": t.frozen,
        })).collect::<Vec<_>>(),
        "actors": s.actors.iter().map(|a| json!({
            "actor_id": a.actor_id, "alive": a.alive, "pid": a.pid, "host": a.host, "env_steps": a.env_steps,
            "episodes": a.episodes, "weights_version": a.weights_version, "weights_lag": a.weights_lag,
            "restarts": a.restarts, "recent_returns": a.recent_returns,
        })).collect::<Vec<_>>(),
        "last_checkpoint": s.last_checkpoint.as_ref().map(|c| json!({
            "phase": c.phase_name, "path": c.path, "unix_ms": c.unix_ms, "weights_version": c.weights_version,
        })),
        "rejected_batches": s.rejected_batches,
        "last_rejection": s.last_rejection,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_torn_last_line_is_skipped_by_readers_and_cut_by_the_next_writer() {
        let dir = std::env::temp_dir().join(format!("psqd-metrics-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(FILE);
        let mut log = MetricsLog::open(&path).unwrap();
        log.append(r#"{"t":1}"#);
        log.append(r#"{"t":2}"#);
        drop(log);
        // A crash in the middle of the third line.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(br#"{"t":3,"ph"#).unwrap();
        drop(f);
        let back = read(&path).unwrap();
        assert_eq!(
            back,
            [serde_json::json!({"t": 1}), serde_json::json!({"t": 2})]
        );
        // The next session cuts the torn tail and appends whole lines after the good ones.
        let mut log = MetricsLog::open(&path).unwrap();
        log.append(r#"{"t":4}"#);
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            "{\"t\":1}\n{\"t\":2}\n{\"t\":4}\n"
        );
        // A bad line that is not the last is corruption, not a torn write.
        std::fs::write(&path, "{\"t\":1}\nnot json\n{\"t\":2}\n").unwrap();
        assert!(read(&path).is_err());
        // A file that is all one torn line.
        std::fs::write(&path, "{\"t\"").unwrap();
        assert!(read(&path).unwrap().is_empty());
        MetricsLog::open(&path).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
