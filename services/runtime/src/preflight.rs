//! Start-up checks before iceoryx2 is touched, so that two conditions give a clear error
//! instead of a crash or iceoryx2's bare `InternalError`:
//!
//! * **/dev/shm without room.** iceoryx2 0.10 sizes its shared-memory segments with
//!   `ftruncate` and touches the pages later; on a full tmpfs that touch is a SIGBUS (the
//!   process dies with no message; seen here with a 16 KiB /dev/shm). The check writes
//!   [`MIN_SHM_FREE_BYTES`] to a probe file in /dev/shm and removes it: a full tmpfs answers
//!   ENOSPC to a write, which is an error we can name.
//! * **iceoryx2 directories of another user.** iceoryx2 creates its root, node and service
//!   directories 0750 for their creator; a second user then cannot create a node there, and
//!   iceoryx2 says only `InternalError`. The check names the directory, its owner and ours.
//!
//! (A service file of another user in directories both may write is refused by iceoryx2 itself
//! with `InsufficientPermissions` and the service's name, which is clear enough.)

use std::io::Write;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

/// Where iceoryx2 0.10 maps its shared memory on Linux (`shm_open`).
pub const SHM_DIR: &str = "/dev/shm";

/// Free room a gecko process asks of /dev/shm: a controller's segments are about 12 MB and a
/// plant's about 15 MB (their apparent sizes with gecko's QoS: recorder buffers of 4096), so
/// 32 MiB lets one whole stack start.
pub const MIN_SHM_FREE_BYTES: usize = 32 << 20;

/// Why gecko refuses to start.
#[derive(Debug, thiserror::Error)]
pub enum PreflightError {
    /// /dev/shm cannot take the segments.
    #[error(
        "{dir} has less than {need_mib} MiB free ({why}): iceoryx2 would die with SIGBUS on a \
         full shared-memory file system; free /dev/shm (stale segments of dead processes: \
         iox2_*) or enlarge it"
    )]
    ShmFull {
        /// The directory.
        dir: String,
        /// What was asked \[MiB\].
        need_mib: usize,
        /// The I/O error.
        why: std::io::Error,
    },
    /// An iceoryx2 directory belongs to another user and is not writable by this one.
    #[error(
        "{dir} belongs to uid {owner} (mode {mode:o}) and uid {uid} cannot write to it: \
         another user's iceoryx2 services live there; run gecko as uid {owner}, or give this \
         user its own iceoryx2 root (global.root-path in config/iceoryx2.toml)"
    )]
    OtherUser {
        /// The directory.
        dir: String,
        /// Its owner.
        owner: u32,
        /// Its permission bits.
        mode: u32,
        /// Our effective uid.
        uid: u32,
    },
}

/// Runs both checks; iceoryx2's root, node and service directories are taken from its
/// configuration (config/iceoryx2.toml, if any).
pub fn check() -> Result<(), PreflightError> {
    check_dirs()?;
    check_shm(Path::new(SHM_DIR), MIN_SHM_FREE_BYTES)
}

/// Fails unless `bytes` can be written to a probe file in `dir` (removed again).
pub fn check_shm(dir: &Path, bytes: usize) -> Result<(), PreflightError> {
    let probe = dir.join(format!("gecko-preflight-{}", std::process::id()));
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&probe)?;
        let chunk = vec![0u8; 1 << 20];
        let mut left = bytes;
        while left > 0 {
            let n = left.min(chunk.len());
            f.write_all(&chunk[..n])?;
            left -= n;
        }
        f.sync_all()
    };
    let result = write();
    let _ = std::fs::remove_file(&probe);
    result.map_err(|why| PreflightError::ShmFull {
        dir: dir.display().to_string(),
        need_mib: bytes >> 20,
        why,
    })
}

/// iceoryx2's directories that exist must be writable by us.
fn check_dirs() -> Result<(), PreflightError> {
    let g = &iceoryx2::config::Config::global_config().global;
    let dirs = [
        PathBuf::from(g.root_path().to_string()),
        PathBuf::from(g.node_dir().to_string()),
        PathBuf::from(g.service_dir().to_string()),
    ];
    let Some(me) = Credentials::of_self() else {
        return Ok(());
    };
    for dir in dirs {
        let Ok(meta) = std::fs::metadata(&dir) else {
            continue;
        };
        if !me.may_write(&meta) {
            return Err(PreflightError::OtherUser {
                dir: dir.display().to_string(),
                owner: meta.uid(),
                mode: meta.mode() & 0o7777,
                uid: me.uid,
            });
        }
    }
    Ok(())
}

/// The effective uid, gid and groups of this process (from /proc/self/status).
struct Credentials {
    uid: u32,
    gid: u32,
    groups: Vec<u32>,
}

impl Credentials {
    fn of_self() -> Option<Self> {
        let text = std::fs::read_to_string("/proc/self/status").ok()?;
        let field = |name: &str| -> Option<Vec<u32>> {
            let rest = text.lines().find_map(|l| l.strip_prefix(name))?;
            Some(
                rest.split_whitespace()
                    .filter_map(|v| v.parse().ok())
                    .collect(),
            )
        };
        // Uid:/Gid: list real, effective, saved, file-system ids.
        Some(Credentials {
            uid: *field("Uid:")?.get(1)?,
            gid: *field("Gid:")?.get(1)?,
            groups: field("Groups:").unwrap_or_default(),
        })
    }

    /// Write and search permission on a directory, as the kernel decides it (root: always).
    fn may_write(&self, meta: &std::fs::Metadata) -> bool {
        let mode = meta.mode();
        if self.uid == 0 {
            return true;
        }
        let bits = if meta.uid() == self.uid {
            mode >> 6
        } else if meta.gid() == self.gid || self.groups.contains(&meta.gid()) {
            mode >> 3
        } else {
            mode
        };
        bits & 0o3 == 0o3
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_probe_that_fits_passes_and_leaves_nothing() {
        let dir = std::env::temp_dir().join(format!("gecko-preflight-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        check_shm(&dir, 3 << 20).unwrap();
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
        let missing = dir.join("missing");
        assert!(matches!(
            check_shm(&missing, 1),
            Err(PreflightError::ShmFull { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
