//! A printer's drive as the host reaches it: the directory a printer reads job files from (a USB
//! mass-storage gadget's image mount, a stick, a share). Put a job there whole and verified, re-attach
//! the drive after a change, and remove the files of ended prints so it never fills. What the file
//! printers without a network upload share (`chitu-serial`, `storage`).
//!
//! Blocking file I/O: drivers call these from `spawn_blocking`.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Every job file a driver writes starts with this, so it removes only its own files.
pub(crate) use crate::printer::job_name::FILE_PREFIX;

/// How long the re-attach command may take (re-binding a USB gadget takes about a second).
pub(crate) const REATTACH_TIMEOUT: Duration = Duration::from_secs(30);

/// Why the storage cannot take a job.
#[derive(Debug, thiserror::Error)]
pub enum StorageError {
    /// The directory is not there or not a directory.
    #[error("storage {path}: {what}")]
    Unusable {
        /// The storage directory.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// Too little free space for the job.
    #[error("storage {path} is full: the job needs {need} bytes, {free} are free")]
    Full {
        /// The storage directory.
        path: PathBuf,
        /// Bytes the job needs.
        need: u64,
        /// Bytes free.
        free: u64,
    },
    /// Writing, syncing or reading back failed.
    #[error("storage {path}: {what}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What was being done.
        what: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The copy read back differs from the job.
    #[error("storage {path}: the copy does not match the job ({what}); removed")]
    Corrupt {
        /// The copy.
        path: PathBuf,
        /// Size or CRC, both values.
        what: String,
    },
    /// The re-attach command failed or took too long.
    #[error("storage re-attach `{command}` {what}")]
    Reattach {
        /// The command.
        command: String,
        /// Exit status and stderr, or the timeout.
        what: String,
    },
}

/// Refuse storage that is missing, not a directory, not writable (read-only mounts too, even for
/// root: a probe file is created), or has less than `need` bytes free.
pub(crate) fn check_usable(dir: &Path, need: u64) -> Result<(), StorageError> {
    let unusable = |what: String| StorageError::Unusable { path: dir.to_path_buf(), what };
    match std::fs::metadata(dir) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(unusable("does not exist (is the USB gadget's image mounted?)".into()))
        }
        Err(e) => return Err(unusable(format!("cannot be read: {e}"))),
        Ok(m) if !m.is_dir() => return Err(unusable("is not a directory".into())),
        Ok(_) => {}
    }
    let probe = dir.join(format!(".{FILE_PREFIX}probe-{}", std::process::id()));
    match std::fs::File::create(&probe) {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
        }
        Err(e) if e.raw_os_error() == Some(nix::libc::EROFS) => return Err(unusable("is read-only".into())),
        Err(e) if e.raw_os_error() == Some(nix::libc::ENOSPC) => {
            return Err(StorageError::Full { path: dir.to_path_buf(), need, free: 0 })
        }
        Err(e) => return Err(unusable(format!("is not writable: {e}"))),
    }
    let st = nix::sys::statvfs::statvfs(dir).map_err(|e| StorageError::Io {
        path: dir.to_path_buf(),
        what: "reading free space".into(),
        source: std::io::Error::from(e),
    })?;
    let free = st.blocks_available() as u64 * st.fragment_size() as u64;
    if free < need {
        return Err(StorageError::Full { path: dir.to_path_buf(), need, free });
    }
    Ok(())
}

/// Copy `job` into `dir` as `name`: written under a temporary name, synced, read back and compared
/// by size and CRC-32, then renamed and the directory synced. Nothing is left behind on failure.
pub(crate) fn put(dir: &Path, job: &Path, name: &str) -> Result<PathBuf, StorageError> {
    let io = |path: &Path, what: &str| {
        let path = path.to_path_buf();
        let what = what.to_string();
        move |source| StorageError::Io { path, what, source }
    };
    let (want_len, want_crc) = size_and_crc(job).map_err(io(job, "reading the job"))?;
    check_usable(dir, want_len)?;
    let tmp = dir.join(format!(".{name}.part"));
    let dest = dir.join(name);
    let copied = (|| {
        let mut src = std::fs::File::open(job).map_err(io(job, "reading the job"))?;
        let mut out = std::fs::File::create(&tmp).map_err(io(&tmp, "creating"))?;
        let mut buf = vec![0u8; 1 << 20];
        loop {
            let n = src.read(&mut buf).map_err(io(job, "reading the job"))?;
            if n == 0 {
                break;
            }
            out.write_all(&buf[..n]).map_err(|e| full_or(dir, want_len, e, io(&tmp, "writing")))?;
        }
        out.sync_all().map_err(|e| full_or(dir, want_len, e, io(&tmp, "syncing")))?;
        drop(out);
        let (len, crc) = size_and_crc(&tmp).map_err(io(&tmp, "reading back"))?;
        if (len, crc) != (want_len, want_crc) {
            return Err(StorageError::Corrupt {
                path: dest.clone(),
                what: format!(
                    "{len} bytes, CRC-32 {crc:08x}; the job has {want_len} bytes, CRC-32 {want_crc:08x}"
                ),
            });
        }
        std::fs::rename(&tmp, &dest).map_err(io(&dest, "renaming into place"))?;
        sync_dir(dir)
    })();
    if copied.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    copied.map(|()| dest)
}

/// ENOSPC while writing is a full drive, whatever statvfs said a moment before.
fn full_or(
    dir: &Path,
    need: u64,
    e: std::io::Error,
    other: impl FnOnce(std::io::Error) -> StorageError,
) -> StorageError {
    if e.raw_os_error() == Some(nix::libc::ENOSPC) {
        StorageError::Full { path: dir.to_path_buf(), need, free: 0 }
    } else {
        other(e)
    }
}

fn sync_dir(dir: &Path) -> Result<(), StorageError> {
    std::fs::File::open(dir).and_then(|d| d.sync_all()).map_err(|source| StorageError::Io {
        path: dir.to_path_buf(),
        what: "syncing the directory".into(),
        source,
    })
}

/// Size and CRC-32 of a file.
pub(crate) fn size_and_crc(path: &Path) -> std::io::Result<(u64, u32)> {
    let mut f = std::fs::File::open(path)?;
    let mut h = crc32fast::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut len = 0u64;
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            return Ok((len, h.finalize()));
        }
        len += n as u64;
        h.update(&buf[..n]);
    }
}

/// Remove the daemon's job files (and stale temporaries) except `keep`; returns the names removed.
pub(crate) fn remove_ended(dir: &Path, keep: Option<&str>) -> Result<Vec<String>, StorageError> {
    let io = |what: &str| {
        let what = what.to_string();
        move |source| StorageError::Io { path: dir.to_path_buf(), what, source }
    };
    let mut removed = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io("listing"))? {
        let entry = entry.map_err(io("listing"))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let ours = crate::printer::job_name::is_ours(&name);
        if !ours || Some(name.as_str()) == keep || !entry.file_type().map_err(io("listing"))?.is_file() {
            continue;
        }
        std::fs::remove_file(entry.path()).map_err(io(&format!("removing {name}")))?;
        removed.push(name);
    }
    if !removed.is_empty() {
        sync_dir(dir)?;
    }
    Ok(removed)
}

/// Run the re-attach command (`sh -c`), waiting at most [`REATTACH_TIMEOUT`].
pub async fn reattach(command: &str) -> Result<(), StorageError> {
    let fail = |what: String| StorageError::Reattach { command: command.to_string(), what };
    let child = tokio::process::Command::new("sh")
        .arg("-c")
        .arg(command)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .map_err(|e| fail(format!("could not be started: {e}")))?;
    match tokio::time::timeout(REATTACH_TIMEOUT, child.wait_with_output()).await {
        Err(_) => Err(fail(format!("did not finish within {} s", REATTACH_TIMEOUT.as_secs()))),
        Ok(Err(e)) => Err(fail(format!("failed: {e}"))),
        Ok(Ok(out)) if out.status.success() => Ok(()),
        Ok(Ok(out)) => {
            Err(fail(format!("failed ({}): {}", out.status, String::from_utf8_lossy(&out.stderr).trim())))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::printer::job_name::file_name_for;
    use crate::slice::format::Format;

    #[test]
    fn a_job_is_copied_whole_and_only_our_ended_files_are_removed() {
        let d = tempfile::tempdir().unwrap();
        let job = d.path().join("job.goo");
        std::fs::write(&job, (0..100_000u32).map(|i| (i % 251) as u8).collect::<Vec<_>>()).unwrap();
        let usb = d.path().join("usb");
        std::fs::create_dir(&usb).unwrap();
        std::fs::write(usb.join("user-model.ctb"), b"not ours").unwrap();
        std::fs::write(usb.join(file_name_for("old-1", Format::Goo)), b"ended print").unwrap();
        let name = file_name_for("job 7/copy 1", Format::Goo);
        assert_eq!(name, "lampshade-job_7_copy_1.goo");
        let dest = put(&usb, &job, &name).unwrap();
        assert_eq!(std::fs::read(&dest).unwrap(), std::fs::read(&job).unwrap());
        let removed = remove_ended(&usb, Some(&name)).unwrap();
        assert_eq!(removed, vec![file_name_for("old-1", Format::Goo)]);
        assert!(usb.join("user-model.ctb").exists(), "a file we did not write stays");
        assert!(dest.exists());
        assert_eq!(remove_ended(&usb, None).unwrap(), vec![name]);
    }

    #[test]
    fn missing_and_non_directory_storage_are_named() {
        let d = tempfile::tempdir().unwrap();
        let e = check_usable(&d.path().join("nope"), 1).unwrap_err().to_string();
        assert!(e.contains("nope") && e.contains("does not exist"), "{e}");
        let f = d.path().join("file");
        std::fs::write(&f, b"x").unwrap();
        let e = check_usable(&f, 1).unwrap_err().to_string();
        assert!(e.contains("not a directory"), "{e}");
        let e = check_usable(d.path(), u64::MAX).unwrap_err().to_string();
        assert!(e.contains("is full"), "{e}");
    }
}
