//! The children's logs, bounded: what a child writes to its stderr reaches
//! `RUN_DIR/logs/<name>.log` through a pipe the coordinator reads, and once the file would
//! pass [`MAX_LOG_BYTES`] it becomes `<name>.log.1` (replacing the one before) and a new file
//! starts. So a child's logs take at most twice that on the run's volume, whatever it writes
//! (a flood of rejections, a loop that logs), and a full disk cannot come from them.

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// The size at which a child's log file is rotated.
pub const MAX_LOG_BYTES: u64 = 64 << 20;

/// One child's log file, rotated at `max_bytes`.
#[derive(Debug)]
pub struct RotatingLog {
    path: PathBuf,
    max_bytes: u64,
    file: File,
    written: u64,
}

impl RotatingLog {
    /// Appends to `path` (restarts of a child add to the same file), rotating at `max_bytes`.
    pub fn open(path: &Path, max_bytes: u64) -> std::io::Result<Self> {
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        let written = file.metadata()?.len();
        Ok(Self {
            path: path.to_owned(),
            max_bytes,
            file,
            written,
        })
    }

    /// The file a full log is rotated to.
    pub fn rotated(path: &Path) -> PathBuf {
        let mut name = path.as_os_str().to_owned();
        name.push(".1");
        PathBuf::from(name)
    }

    /// Writes `bytes`, first rotating if they would take the file past its bound (a chunk
    /// larger than the bound is cut to it: the log keeps its newest bytes).
    pub fn write(&mut self, mut bytes: &[u8]) -> std::io::Result<()> {
        if bytes.len() as u64 > self.max_bytes {
            bytes = &bytes[bytes.len() - self.max_bytes as usize..];
        }
        if self.written > 0 && self.written + bytes.len() as u64 > self.max_bytes {
            match std::fs::rename(&self.path, Self::rotated(&self.path)) {
                // Rotated before, its new file never made (a full disk): make it now.
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                other => other?,
            }
            self.file = OpenOptions::new()
                .create(true)
                .append(true)
                .open(&self.path)?;
            self.written = 0;
        }
        self.file.write_all(bytes)?;
        self.written += bytes.len() as u64;
        Ok(())
    }
}

/// Copies what `from` (a child's stderr) yields into `log` until it closes, on a thread of its
/// own. A write that fails (a full disk) drops that chunk and goes on: the child never blocks
/// on its log.
pub fn copy_in_background(
    mut from: impl Read + Send + 'static,
    mut log: RotatingLog,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("child-log".into())
        .spawn(move || {
            let mut buf = vec![0u8; 64 << 10];
            loop {
                match from.read(&mut buf) {
                    Ok(0) => break,
                    Ok(n) => {
                        let _ = log.write(&buf[..n]);
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Err(_) => break,
                }
            }
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("psqd-child-log-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_log_past_its_bound_is_rotated_once_and_the_newest_bytes_stay() {
        let d = dir("rotate");
        let path = d.join("actor-0.log");
        std::fs::write(&path, b"before a restart\n").unwrap();
        let mut log = RotatingLog::open(&path, 100).unwrap();
        assert_eq!(log.written, 17, "a restart appends");
        log.write(&[b'a'; 80]).unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().len(), 97);
        log.write(&[b'b'; 10]).unwrap();
        // 97 + 10 > 100: the first file is rotated whole, the new one has the 10 bytes.
        assert_eq!(
            std::fs::metadata(RotatingLog::rotated(&path))
                .unwrap()
                .len(),
            97
        );
        assert_eq!(std::fs::read(&path).unwrap(), [b'b'; 10]);
        for _ in 0..30 {
            log.write(&[b'c'; 30]).unwrap();
        }
        let sizes = |p: &Path| std::fs::metadata(p).unwrap().len();
        assert!(sizes(&path) <= 100 && sizes(&RotatingLog::rotated(&path)) <= 100);
        // One chunk above the bound keeps its end.
        let mut tail = vec![b'x'; 150];
        tail.extend_from_slice(b"end");
        log.write(&tail).unwrap();
        let kept = std::fs::read(&path).unwrap();
        assert_eq!(kept.len(), 100);
        assert!(kept.ends_with(b"end"));
        let _ = std::fs::remove_dir_all(&d);
    }

    /// A real child that writes 5 MB to its stderr, through the pipe: its log files together
    /// stay within twice the bound, and the newest line is in the current file.
    #[test]
    fn a_childs_flood_of_stderr_stays_within_twice_the_bound() {
        let d = dir("flood");
        let path = d.join("learner.log");
        let mut child = std::process::Command::new("sh")
            .arg("-c")
            .arg("yes 'a rejected batch, again' | head -c 5000000 >&2; echo last line >&2")
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let log = RotatingLog::open(&path, 1 << 20).unwrap();
        let copier = copy_in_background(child.stderr.take().unwrap(), log).unwrap();
        assert!(child.wait().unwrap().success());
        copier.join().unwrap();
        let current = std::fs::read_to_string(&path).unwrap();
        let rotated = std::fs::metadata(RotatingLog::rotated(&path))
            .unwrap()
            .len();
        assert!(current.len() as u64 <= 1 << 20 && rotated <= 1 << 20);
        assert!(
            current.ends_with("last line\n"),
            "{}",
            &current[current.len() - 40..]
        );
        let _ = std::fs::remove_dir_all(&d);
    }
}
