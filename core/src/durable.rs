//! Writing files so that a crash at any instant leaves either the old version or the new one,
//! never a torn mix: write a fresh temporary file, `fsync` it, `rename` it over the target, then
//! `fsync` the directory so the rename itself is on disk. Checkpoint switches, `run_state.json`
//! and `summary.json` all go through here.

use std::io::Write;
use std::path::{Path, PathBuf};

/// Suffix of the temporary files [`write_atomic`] creates next to their targets; a file with it
/// that outlived its writer is a crashed write and may be removed.
pub const TMP_SUFFIX: &str = ".tmp";

/// The temporary sibling `write_atomic` writes `path`'s new content to (`name.<pid>.tmp`).
fn tmp_path(path: &Path) -> std::io::Result<PathBuf> {
    let name = path
        .file_name()
        .ok_or_else(|| std::io::Error::other(format!("{} names no file", path.display())))?;
    let mut tmp = name.to_os_string();
    tmp.push(format!(".{}{TMP_SUFFIX}", std::process::id()));
    Ok(path.with_file_name(tmp))
}

/// Replaces `path` with `bytes` atomically and durably: readers (and a reboot) see the old
/// content or the new, never a part.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_atomic_with_mode(path, bytes, 0o666)
}

/// [`write_atomic`] creating the file with permission bits `mode` (before the umask), e.g.
/// `0o600` for a secret only its owner may read — from its first byte on.
pub fn write_atomic_with_mode(path: &Path, bytes: &[u8], mode: u32) -> std::io::Result<()> {
    use std::os::unix::fs::OpenOptionsExt;
    let tmp = tmp_path(path)?;
    // A file with this process's id in its name can only be a dead process's leftover.
    let _ = std::fs::remove_file(&tmp);
    let written = (|| {
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(mode)
            .open(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written?;
    sync_dir(parent_of(path))
}

/// Writes a new file (its name must not exist yet) and `fsync`s it; the caller syncs the
/// directory once it has written all of a set.
pub fn write_new_synced(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_new_synced_with_mode(path, bytes, 0o666)
}

/// [`write_new_synced`] creating the file with permission bits `mode` (before the umask), e.g.
/// `0o600` for a key or a token.
pub fn write_new_synced_with_mode(path: &Path, bytes: &[u8], mode: u32) -> std::io::Result<()> {
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(mode)
        .open(path)?;
    f.write_all(bytes)?;
    f.sync_all()
}

/// `fsync` of a directory: makes the creation, rename and removal of its entries durable.
pub fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

/// The directory holding `path` (`.` for a bare name).
pub fn parent_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Whether `name` is a temporary file left by [`write_atomic`] for a target called `target`.
pub fn is_tmp_of(name: &str, target: &str) -> bool {
    name.strip_prefix(target)
        .and_then(|rest| rest.strip_prefix('.'))
        .and_then(|rest| rest.strip_suffix(TMP_SUFFIX))
        .is_some_and(|pid| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_whole_files_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("psqd-durable-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("state.json");
        write_atomic(&path, b"one").unwrap();
        write_atomic(&path, b"two, longer").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"two, longer");
        let names: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["state.json"]);
        // A secret is private from its first byte.
        use std::os::unix::fs::PermissionsExt;
        write_atomic_with_mode(&dir.join("token"), b"t", 0o600).unwrap();
        let mode = std::fs::metadata(dir.join("token"))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o777, 0o600);
        std::fs::remove_file(dir.join("token")).unwrap();
        // A write into a missing directory fails and leaves nothing behind.
        assert!(write_atomic(&dir.join("missing/x"), b"x").is_err());
        // New files refuse to overwrite.
        write_new_synced(&dir.join("new"), b"a").unwrap();
        assert!(write_new_synced(&dir.join("new"), b"b").is_err());
        assert_eq!(std::fs::read(dir.join("new")).unwrap(), b"a");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn temporaries_are_recognised_by_name() {
        let tmp = tmp_path(Path::new("/x/LATEST")).unwrap();
        let name = tmp.file_name().unwrap().to_str().unwrap();
        assert!(is_tmp_of(name, "LATEST"), "{name}");
        assert!(!is_tmp_of("LATEST", "LATEST"));
        assert!(!is_tmp_of("LATEST.tmp", "LATEST"));
        assert!(!is_tmp_of("LATEST.x1.tmp", "LATEST"));
        assert!(!is_tmp_of("OTHER.12.tmp", "LATEST"));
    }
}
