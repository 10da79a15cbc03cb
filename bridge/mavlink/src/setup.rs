//! The bridge's and the sim-autopilot's configuration checks: the `[mavlink]` table and the
//! MAVLink 2 signing key (reading it, and making a fresh one: `gecko keygen`).
//!
//! A key file is trusted only if nobody else could have written or read it: a regular file
//! (not a FIFO, a device or a symlink), owned by the user running the process, with no
//! permission for group or others. It is opened with `O_NOFOLLOW | O_NONBLOCK` and checked
//! with `fstat` on the open descriptor, so a FIFO cannot hang start-up and the file checked
//! is the file read; at most [`MAX_KEY_FILE_BYTES`] are read.

use std::io::{Read, Write};
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::path::Path;

use gecko_config::{MavlinkParams, Scenario};
use nix::fcntl::OFlag;

use crate::codec::{Decoder, Encoder, Signer, SigningState, Verifier};
use crate::signing_state::{self, StateFileError, Store};

/// Why a link cannot be set up.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    /// The config has no `[mavlink]` table.
    #[error("{0}: no [mavlink] table: the bridge needs one (see configs/hil-udp.toml)")]
    NoMavlink(String),
    /// The signing key file is unusable.
    #[error("signing key {path}: {reason}")]
    Key {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
    /// The signing state file is unusable.
    #[error(transparent)]
    State(#[from] StateFileError),
}

/// One end's signing, from its config: the key, the timestamps saved by its last run, and
/// where they are saved.
#[derive(Clone)]
pub struct SigningSetup {
    key: Key,
    link_id: u8,
    saved: SigningState,
    state_path: std::path::PathBuf,
}

impl std::fmt::Debug for SigningSetup {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The key stays out of logs.
        f.debug_struct("SigningSetup")
            .field("link_id", &self.link_id)
            .field("saved", &self.saved)
            .field("state_path", &self.state_path)
            .finish_non_exhaustive()
    }
}

impl SigningSetup {
    /// The signing of `role` (`bridge`, `sim-autopilot`; it names the state file) as `m`
    /// configures it: `None` when the config runs unsigned (`insecure_unsigned`).
    pub fn load(m: &MavlinkParams, role: &str) -> Result<Option<Self>, SetupError> {
        let (Some(key_file), Some(dir)) = (&m.signing_key_file, m.signing_state_dir()) else {
            return Ok(None);
        };
        let key = load_key(key_file)?;
        let state_path = signing_state::state_path(&dir, role);
        let saved = signing_state::load(&state_path)?;
        if saved.is_none() {
            tracing::info!(
                state = %state_path.display(),
                "no signing state yet: accepting only frames stamped from now on"
            );
        }
        Ok(Some(SigningSetup {
            key,
            link_id: m.signing_link_id,
            saved: saved.unwrap_or_default(),
            state_path,
        }))
    }

    /// The receive side, refusing what is stamped at or before `start` (signing units: take
    /// it before the link opens) and what the saved streams already had.
    pub fn decoder(&self, start: u64) -> Decoder {
        Decoder::with_verifier(Some(Verifier::new(self.key, start, &self.saved)))
    }

    /// The send side, for frames from (`system_id`, `component_id`), its timestamps above
    /// the saved one and the clock.
    pub fn encoder(&self, system_id: u8, component_id: u8) -> Encoder {
        let signer = Signer::new(
            self.key,
            self.link_id,
            &self.saved,
            crate::codec::signing_now,
        );
        Encoder::with_signer(system_id, component_id, Some(signer))
    }

    /// Where the running end saves its timestamps.
    pub fn store(&self) -> Store {
        Store::new(self.state_path.clone())
    }

    /// The state file.
    pub fn state_path(&self) -> &Path {
        &self.state_path
    }
}

/// The largest key file read \[bytes\]: a key is 32 bytes, or 64 hex digits and a newline.
pub const MAX_KEY_FILE_BYTES: u64 = 1024;

/// A MAVLink 2 signing key.
pub type Key = [u8; 32];

fn key_err(path: &Path, reason: impl Into<String>) -> SetupError {
    SetupError::Key {
        path: path.display().to_string(),
        reason: reason.into(),
    }
}

/// What `fstat` says about an open key file, as far as trust goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KeyFileMeta {
    /// A regular file.
    pub regular: bool,
    /// Its owner.
    pub uid: u32,
    /// Its permission bits.
    pub mode: u32,
    /// Its size \[bytes\].
    pub size: u64,
}

/// Refuses a key file that is not a regular file, belongs to someone other than `euid`, lets
/// group or others in, or is larger than [`MAX_KEY_FILE_BYTES`].
pub fn check_key_meta(m: &KeyFileMeta, euid: u32) -> Result<(), String> {
    if !m.regular {
        return Err("not a regular file (a FIFO, device or directory cannot be a key)".into());
    }
    if m.uid != euid {
        return Err(format!(
            "owned by uid {}, not by the user running this process (uid {euid}): \
             a key someone else controls is not a secret",
            m.uid
        ));
    }
    let mode = m.mode & 0o7777;
    if mode & 0o077 != 0 {
        return Err(format!(
            "mode {mode:04o} lets others read or write the key; it must be 0600 or stricter \
             (chmod 600 FILE)"
        ));
    }
    if m.size > MAX_KEY_FILE_BYTES {
        return Err(format!(
            "{} bytes: a key file is 32 raw bytes or 64 hex digits (at most {MAX_KEY_FILE_BYTES} bytes are read)",
            m.size
        ));
    }
    Ok(())
}

/// Parses a key: 32 raw bytes, or 64 hex digits (a trailing newline is allowed); all-zero
/// keys are refused (they are what an unset key looks like).
pub fn parse_key(bytes: &[u8]) -> Result<Key, String> {
    let wrong = || {
        format!(
            "{} bytes: expected 32 raw bytes or 64 hex digits",
            bytes.len()
        )
    };
    let mut k = [0u8; 32];
    if bytes.len() == 32 {
        k.copy_from_slice(bytes);
    } else {
        let text = std::str::from_utf8(bytes)
            .map(str::trim_end)
            .map_err(|_| wrong())?;
        if text.len() != 64 || !text.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(wrong());
        }
        for (i, byte) in k.iter_mut().enumerate() {
            *byte = u8::from_str_radix(&text[2 * i..2 * i + 2], 16).map_err(|e| e.to_string())?;
        }
    }
    if k == [0u8; 32] {
        return Err("the key is all zeros: make a real one with `gecko keygen FILE`".into());
    }
    Ok(k)
}

/// Reads a MAVLink 2 signing key (see the module's rules and [`parse_key`]).
pub fn load_key(path: &Path) -> Result<Key, SetupError> {
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags((OFlag::O_NOFOLLOW | OFlag::O_NONBLOCK | OFlag::O_CLOEXEC).bits())
        .open(path)
        .map_err(|e| match e.raw_os_error() {
            Some(code) if code == nix::errno::Errno::ELOOP as i32 => {
                key_err(path, "is a symlink: name the key file itself")
            }
            _ if e.kind() == std::io::ErrorKind::NotFound => key_err(
                path,
                format!("{e}: make one with `gecko keygen {}`", path.display()),
            ),
            _ => key_err(path, e.to_string()),
        })?;
    let meta = file.metadata().map_err(|e| key_err(path, e.to_string()))?;
    check_key_meta(
        &KeyFileMeta {
            regular: meta.file_type().is_file(),
            uid: meta.uid(),
            mode: meta.mode(),
            size: meta.len(),
        },
        nix::unistd::geteuid().as_raw(),
    )
    .map_err(|reason| key_err(path, reason))?;
    let mut bytes = Vec::with_capacity(MAX_KEY_FILE_BYTES as usize + 1);
    (&mut file)
        .take(MAX_KEY_FILE_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| key_err(path, e.to_string()))?;
    if bytes.len() as u64 > MAX_KEY_FILE_BYTES {
        return Err(key_err(path, "grew past the size fstat gave while read"));
    }
    parse_key(&bytes).map_err(|reason| key_err(path, reason))
}

/// Writes a fresh random key to `path` as 64 hex digits and a newline: created with
/// `O_EXCL` (an existing file, or a symlink there, is refused, never overwritten), mode
/// 0600, from the kernel's random source (`/dev/urandom`), synced to disk.
pub fn keygen(path: &Path) -> Result<(), SetupError> {
    let mut key = [0u8; 32];
    let mut random = std::fs::File::open("/dev/urandom")
        .map_err(|e| key_err(path, format!("cannot open /dev/urandom: {e}")))?;
    let is_char_device = {
        use std::os::unix::fs::FileTypeExt;
        random
            .metadata()
            .map(|m| m.file_type().is_char_device())
            .unwrap_or(false)
    };
    if !is_char_device {
        return Err(key_err(path, "/dev/urandom is not a character device"));
    }
    random
        .read_exact(&mut key)
        .map_err(|e| key_err(path, format!("cannot read /dev/urandom: {e}")))?;
    if key == [0u8; 32] {
        return Err(key_err(path, "/dev/urandom gave 32 zero bytes"));
    }
    let mut text = String::with_capacity(65);
    for b in key {
        text.push_str(&format!("{b:02x}"));
    }
    text.push('\n');
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .custom_flags((OFlag::O_NOFOLLOW | OFlag::O_CLOEXEC).bits())
        .open(path)
        .map_err(|e| {
            if e.kind() == std::io::ErrorKind::AlreadyExists {
                key_err(path, "already exists: a key is never overwritten (remove it first to replace it, and give the new key to the flight controller)")
            } else {
                key_err(path, e.to_string())
            }
        })?;
    file.write_all(text.as_bytes())
        .and_then(|()| file.sync_all())
        .map_err(|e| key_err(path, e.to_string()))?;
    Ok(())
}

/// The `[mavlink]` table of a scenario, or a clear error.
pub fn mavlink_params(s: &Scenario) -> Result<&MavlinkParams, SetupError> {
    s.mavlink
        .as_ref()
        .ok_or_else(|| SetupError::NoMavlink(s.source.display().to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;
    use std::path::PathBuf;

    fn scratch(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("gecko-mavlink-setup-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn write_key(dir: &Path, bytes: &[u8], mode: u32) -> PathBuf {
        let p = dir.join("k");
        std::fs::write(&p, bytes).unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
        p
    }

    fn reason(r: Result<Key, SetupError>) -> String {
        match r {
            Err(SetupError::Key { reason, .. }) => reason,
            other => panic!("expected a key error, got {other:?}"),
        }
    }

    #[test]
    fn raw_and_hex_keys_load_and_keygen_writes_one_that_loads() {
        let d = scratch("ok");
        let raw = write_key(&d, &[7u8; 32], 0o600);
        assert_eq!(load_key(&raw).unwrap(), [7u8; 32]);
        let hex = d.join("hex");
        std::fs::write(&hex, format!("{}\n", "0a".repeat(32))).unwrap();
        std::fs::set_permissions(&hex, std::fs::Permissions::from_mode(0o400)).unwrap();
        assert_eq!(load_key(&hex).unwrap(), [0x0a; 32]);
        let fresh = d.join("fresh.key");
        keygen(&fresh).unwrap();
        let meta = std::fs::metadata(&fresh).unwrap();
        assert_eq!(meta.permissions().mode() & 0o777, 0o600);
        let a = load_key(&fresh).unwrap();
        let other = d.join("other.key");
        keygen(&other).unwrap();
        assert_ne!(a, load_key(&other).unwrap(), "two fresh keys are equal");
    }

    #[test]
    fn keygen_never_overwrites_a_file_or_follows_a_symlink() {
        let d = scratch("excl");
        let existing = write_key(&d, &[9u8; 32], 0o600);
        let e = reason(keygen(&existing).map(|()| [0u8; 32]));
        assert!(e.contains("already exists"), "{e}");
        assert_eq!(std::fs::read(&existing).unwrap(), [9u8; 32]);
        let target = d.join("target");
        let link = d.join("link");
        std::os::unix::fs::symlink(&target, &link).unwrap();
        assert!(keygen(&link).is_err());
        assert!(!target.exists(), "keygen wrote through a symlink");
    }

    #[test]
    fn a_key_others_can_read_is_refused() {
        let d = scratch("mode");
        for mode in [0o644, 0o640, 0o604, 0o660] {
            let p = write_key(&d, &[1u8; 32], mode);
            let e = reason(load_key(&p));
            assert!(e.contains(&format!("mode {mode:04o}")), "{e}");
        }
    }

    #[test]
    fn a_fifo_is_refused_at_once_instead_of_hanging() {
        let d = scratch("fifo");
        let p = d.join("fifo");
        nix::unistd::mkfifo(&p, nix::sys::stat::Mode::from_bits_truncate(0o600)).unwrap();
        let t0 = std::time::Instant::now();
        let e = reason(load_key(&p));
        assert!(e.contains("not a regular file"), "{e}");
        assert!(t0.elapsed() < std::time::Duration::from_secs(1));
    }

    #[test]
    fn a_symlink_to_a_good_key_is_refused() {
        let d = scratch("symlink");
        let real = write_key(&d, &[3u8; 32], 0o600);
        let link = d.join("link");
        std::os::unix::fs::symlink(&real, &link).unwrap();
        let e = reason(load_key(&link));
        assert!(e.contains("symlink"), "{e}");
    }

    #[test]
    fn a_huge_key_file_is_refused_without_reading_it() {
        let d = scratch("huge");
        let p = d.join("huge");
        let f = std::fs::File::create(&p).unwrap();
        // Sparse: 2 GB on paper, nothing on disk.
        f.set_len(2_000_000_000).unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
        let e = reason(load_key(&p));
        assert!(e.contains("2000000000 bytes"), "{e}");
    }

    #[test]
    fn wrong_lengths_and_an_all_zero_key_are_refused() {
        let d = scratch("content");
        for bad in [&b""[..], &[1u8; 31][..], &[1u8; 33][..], b"00ff\n"] {
            let p = write_key(&d, bad, 0o600);
            let e = reason(load_key(&p));
            assert!(e.contains("expected 32 raw bytes or 64 hex digits"), "{e}");
        }
        let p = write_key(&d, &[0u8; 32], 0o600);
        assert!(reason(load_key(&p)).contains("all zeros"));
        let p = write_key(&d, format!("{}\n", "0".repeat(64)).as_bytes(), 0o600);
        assert!(reason(load_key(&p)).contains("all zeros"));
        let p = d.join("missing");
        assert!(reason(load_key(&p)).contains("gecko keygen"));
    }

    #[test]
    fn a_key_owned_by_another_user_is_refused() {
        let good = KeyFileMeta {
            regular: true,
            uid: 1000,
            mode: 0o100600,
            size: 32,
        };
        assert!(check_key_meta(&good, 1000).is_ok());
        let e = check_key_meta(&good, 1001).unwrap_err();
        assert!(
            e.contains("owned by uid 1000") && e.contains("uid 1001"),
            "{e}"
        );
        // And for real, where the test may chown (it runs as root in CI).
        if nix::unistd::geteuid().is_root() {
            let d = scratch("owner");
            let p = write_key(&d, &[5u8; 32], 0o600);
            nix::unistd::chown(&p, Some(nix::unistd::Uid::from_raw(4242)), None).unwrap();
            assert!(reason(load_key(&p)).contains("owned by uid 4242"));
        }
    }
}
