//! The signing timestamps kept across restarts, as the MAVLink 2 signing spec asks: each end
//! saves the last timestamp it sent and the last it accepted per stream, and a restarted end
//! refuses what is not newer (a frame recorded before the restart and replayed after it).
//!
//! The file is text, one record a line:
//!
//! ```text
//! gecko-signing-state 1
//! sent LINK_ID TIMESTAMP
//! accepted LINK_ID SYSTEM_ID COMPONENT_ID TIMESTAMP
//! ```
//!
//! (timestamps in 10 us since 2015-01-01). It is written atomically (a temporary file in the
//! same directory, fsync, rename, fsync of the directory), once a second while running (by a
//! writer thread, off the loop) and at exit ([`Store`]). A missing file means "start from now". A file that does not parse, or
//! that someone else could have written, is an error: it is not ours to trust, and starting
//! from now instead would silently give up protection for frames stamped ahead of our clock.
//! The error says to remove the file, which then means "start from now".

use std::io::{Read, Write};
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};

use nix::fcntl::OFlag;

use crate::codec::{
    Decoder, Encoder, SigningState, StreamStamp, MAX_SIGNING_TIMESTAMP, MAX_STREAMS,
};

/// The first line of a state file.
const MAGIC: &str = "gecko-signing-state 1";
/// The largest state file read \[bytes\].
const MAX_BYTES: u64 = 4096;
/// How often a running end saves \[ns\].
pub const SAVE_PERIOD_NS: u64 = 1_000_000_000;

/// Why the state file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum StateFileError {
    /// It could not be read or written.
    #[error("signing state {path}: {reason}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
    /// It is not a state file, or it could have been written by someone else.
    #[error("signing state {path}: {reason}; remove it to start from now")]
    Untrusted {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

/// The state file of `role` (`bridge`, `sim-autopilot`) in `dir`.
pub fn state_path(dir: &Path, role: &str) -> PathBuf {
    dir.join(format!("{role}.signing-state"))
}

/// Parses a state file's text.
pub fn parse(text: &str) -> Result<SigningState, String> {
    let mut lines = text.lines();
    if lines.next() != Some(MAGIC) {
        return Err(format!("does not start with {MAGIC:?}"));
    }
    let mut state = SigningState::default();
    let mut n = 0;
    for (i, line) in lines.enumerate() {
        let at = |what: &str| format!("line {}: {what}: {line:?}", i + 2);
        let f: Vec<&str> = line.split_ascii_whitespace().collect();
        let int = |s: &str, max: u64| -> Result<u64, String> {
            s.parse::<u64>()
                .ok()
                .filter(|v| *v <= max)
                .ok_or_else(|| at(&format!("{s:?} is not an integer in 0..={max}")))
        };
        match f.as_slice() {
            [] => {}
            ["sent", link, t] => {
                if state.sent.is_some() {
                    return Err(at("a second `sent` line"));
                }
                state.sent = Some((int(link, 255)? as u8, int(t, MAX_SIGNING_TIMESTAMP)?));
            }
            ["accepted", link, sys, comp, t] => {
                if n == MAX_STREAMS {
                    return Err(at(&format!("more than {MAX_STREAMS} streams")));
                }
                let s = StreamStamp {
                    link_id: int(link, 255)? as u8,
                    system_id: int(sys, 255)? as u8,
                    component_id: int(comp, 255)? as u8,
                    timestamp: int(t, MAX_SIGNING_TIMESTAMP)?,
                };
                let key = |x: &StreamStamp| (x.link_id, x.system_id, x.component_id);
                if state.accepted[..n]
                    .iter()
                    .flatten()
                    .any(|x| key(x) == key(&s))
                {
                    return Err(at("a stream given twice"));
                }
                state.accepted[n] = Some(s);
                n += 1;
            }
            _ => return Err(at("expected `sent LINK TS` or `accepted LINK SYS COMP TS`")),
        }
    }
    Ok(state)
}

/// The text of a state file.
pub fn format(state: &SigningState) -> String {
    let mut s = format!("{MAGIC}\n");
    if let Some((link, t)) = state.sent {
        s.push_str(&format!("sent {link} {t}\n"));
    }
    for a in state.accepted.iter().flatten() {
        s.push_str(&format!(
            "accepted {} {} {} {}\n",
            a.link_id, a.system_id, a.component_id, a.timestamp
        ));
    }
    s
}

/// Reads the state file at `path`: `Ok(None)` if there is none (start from now).
pub fn load(path: &Path) -> Result<Option<SigningState>, StateFileError> {
    let io = |reason: String| StateFileError::Io {
        path: path.display().to_string(),
        reason,
    };
    let untrusted = |reason: String| StateFileError::Untrusted {
        path: path.display().to_string(),
        reason,
    };
    let mut file = match std::fs::OpenOptions::new()
        .read(true)
        .custom_flags((OFlag::O_NOFOLLOW | OFlag::O_NONBLOCK | OFlag::O_CLOEXEC).bits())
        .open(path)
    {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) if e.raw_os_error() == Some(nix::errno::Errno::ELOOP as i32) => {
            return Err(untrusted("is a symlink".into()))
        }
        Err(e) => return Err(io(e.to_string())),
    };
    let meta = file.metadata().map_err(|e| io(e.to_string()))?;
    let euid = nix::unistd::geteuid().as_raw();
    if !meta.file_type().is_file() {
        return Err(untrusted("not a regular file".into()));
    }
    if meta.uid() != euid {
        return Err(untrusted(format!(
            "owned by uid {}, not by this process's user (uid {euid})",
            meta.uid()
        )));
    }
    if meta.mode() & 0o022 != 0 {
        return Err(untrusted(format!(
            "mode {:04o} lets others write it",
            meta.mode() & 0o7777
        )));
    }
    if meta.len() > MAX_BYTES {
        return Err(untrusted(format!(
            "{} bytes, more than a state file's {MAX_BYTES}",
            meta.len()
        )));
    }
    let mut text = String::new();
    (&mut file)
        .take(MAX_BYTES)
        .read_to_string(&mut text)
        .map_err(|e| untrusted(format!("not text: {e}")))?;
    parse(&text).map(Some).map_err(untrusted)
}

/// Writes `state` to `path` atomically: a temporary file beside it (mode 0600), fsync,
/// rename over the old one, fsync of the directory.
pub fn save(path: &Path, state: &SigningState) -> Result<(), StateFileError> {
    let io = |reason: String| StateFileError::Io {
        path: path.display().to_string(),
        reason,
    };
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| io("no file name".into()))?
        .to_string_lossy();
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .custom_flags((OFlag::O_NOFOLLOW | OFlag::O_CLOEXEC).bits())
            .open(&tmp)?;
        f.write_all(format(state).as_bytes())?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)?;
        std::fs::File::open(dir)?.sync_all()
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io(e.to_string())
    })
}

/// A running end's state file: saved once a second and at exit.
///
/// A save (write, two fsyncs, rename) takes about 12 ms on the ext4 disk of the test machine:
/// far more than a 1 kHz loop has. So the loop only hands a snapshot (a `Copy` value, no
/// allocation) to a writer thread through a one-slot channel; if the writer is still busy,
/// the snapshot is skipped and the next second's supersedes it. At exit the writer is joined
/// and the final state written from the caller's thread.
#[derive(Debug)]
pub struct Store {
    path: PathBuf,
    next_save_ns: Option<u64>,
    last_handed: Option<SigningState>,
    writer: Option<(SyncSender<SigningState>, std::thread::JoinHandle<()>)>,
}

/// How often a failing save is logged \[s\].
const FAILURE_LOG_PERIOD_S: u64 = 60;

/// The state a decoder and an encoder hold now.
pub fn snapshot(decoder: &Decoder, encoder: &Encoder) -> SigningState {
    SigningState {
        sent: encoder.sent(),
        accepted: decoder.accepted().unwrap_or([None; MAX_STREAMS]),
    }
}

/// The writer thread: saves each snapshot it is given; a failure is logged at most once a
/// minute and the end runs on (the timestamps in memory still protect this run; only the
/// next start would know less).
fn writer(path: PathBuf, rx: Receiver<SigningState>) {
    let mut last_failure_log: Option<std::time::Instant> = None;
    for state in rx {
        if let Err(e) = save(&path, &state) {
            if last_failure_log.is_none_or(|t| t.elapsed().as_secs() >= FAILURE_LOG_PERIOD_S) {
                last_failure_log = Some(std::time::Instant::now());
                tracing::warn!("{e}: a restart will not know the newest timestamps");
            }
        }
    }
}

impl Store {
    /// The store of the state file at `path`, with its writer thread.
    pub fn new(path: PathBuf) -> Self {
        let (tx, rx) = sync_channel(1);
        let for_writer = path.clone();
        let writer = std::thread::Builder::new()
            .name("signing-state".into())
            .spawn(move || writer(for_writer, rx))
            .map_err(|e| tracing::warn!("no signing-state writer thread ({e}): saved only at exit"))
            .ok()
            .map(|h| (tx, h));
        Store {
            path,
            next_save_ns: None,
            last_handed: None,
            writer,
        }
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The state to save at `now_ns`, if a second has passed since the last one and it
    /// changed.
    pub fn due(&mut self, now_ns: u64, state: SigningState) -> Option<SigningState> {
        if self.next_save_ns.is_some_and(|n| now_ns < n) {
            return None;
        }
        self.next_save_ns = Some(now_ns.saturating_add(SAVE_PERIOD_NS));
        (self.last_handed != Some(state)).then_some(state)
    }

    /// Hands the state to the writer if it is due ([`Store::due`]); never blocks.
    pub fn tick(&mut self, now_ns: u64, decoder: &Decoder, encoder: &Encoder) {
        let Some(state) = self.due(now_ns, snapshot(decoder, encoder)) else {
            return;
        };
        if let Some((tx, _)) = &self.writer {
            match tx.try_send(state) {
                Ok(()) => self.last_handed = Some(state),
                // Busy with the last one: this one is superseded a second later.
                Err(TrySendError::Full(_)) => {}
                Err(TrySendError::Disconnected(_)) => {
                    tracing::warn!("the signing-state writer stopped: saved only at exit");
                    self.writer = None;
                }
            }
        }
    }

    /// Stops the writer and saves the state now (at exit).
    pub fn save_now(&mut self, decoder: &Decoder, encoder: &Encoder) -> Result<(), StateFileError> {
        if let Some((tx, handle)) = self.writer.take() {
            drop(tx);
            let _ = handle.join();
        }
        let state = snapshot(decoder, encoder);
        save(&self.path, &state)?;
        self.last_handed = Some(state);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn scratch(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("gecko-signing-state-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn example() -> SigningState {
        let mut s = SigningState {
            sent: Some((1, 35_000_000_000_123)),
            ..Default::default()
        };
        s.accepted[0] = Some(StreamStamp {
            link_id: 1,
            system_id: 1,
            component_id: 191,
            timestamp: 35_000_000_000_456,
        });
        s
    }

    #[test]
    fn a_state_round_trips_through_its_file_and_a_missing_file_is_none() {
        let d = scratch("round-trip");
        let p = state_path(&d, "bridge");
        assert_eq!(load(&p).unwrap(), None);
        save(&p, &example()).unwrap();
        assert_eq!(load(&p).unwrap(), Some(example()));
        let mode = std::fs::metadata(&p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        // Saved again over the old one; no temporary file left behind.
        save(&p, &SigningState::default()).unwrap();
        assert_eq!(load(&p).unwrap(), Some(SigningState::default()));
        let names: Vec<_> = std::fs::read_dir(&d)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[test]
    fn a_corrupt_state_file_is_a_clear_error() {
        let d = scratch("corrupt");
        let p = state_path(&d, "bridge");
        for bad in [
            "",
            "hello\n",
            "gecko-signing-state 1\nsent 1\n",
            "gecko-signing-state 1\nsent 1 x\n",
            "gecko-signing-state 1\nsent 256 5\n",
            "gecko-signing-state 1\naccepted 1 1 1 281474976710656\n",
            "gecko-signing-state 1\naccepted 1 1 1 5\naccepted 1 1 1 6\n",
            "gecko-signing-state 1\nsent 1 5\nsent 1 6\n",
        ] {
            std::fs::write(&p, bad).unwrap();
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
            let e = load(&p).unwrap_err().to_string();
            assert!(e.contains("remove it to start from now"), "{bad:?}: {e}");
        }
        std::fs::write(&p, [0xffu8, 0xfe, 0x00]).unwrap();
        assert!(load(&p).is_err());
    }

    #[test]
    fn a_state_file_others_could_write_or_a_symlink_is_refused() {
        let d = scratch("untrusted");
        let p = state_path(&d, "bridge");
        save(&p, &example()).unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o666)).unwrap();
        assert!(load(&p)
            .unwrap_err()
            .to_string()
            .contains("lets others write"));
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
        let link = d.join("link");
        std::os::unix::fs::symlink(&p, &link).unwrap();
        assert!(load(&link).unwrap_err().to_string().contains("symlink"));
    }

    #[test]
    fn the_store_saves_at_most_once_a_second_and_only_changes() {
        let mut store = Store::new(std::env::temp_dir().join("unused"));
        let a = example();
        let mut b = a;
        b.sent = Some((1, 35_000_000_000_999));
        assert_eq!(store.due(0, a), Some(a));
        store.last_handed = Some(a);
        assert_eq!(
            store.due(SAVE_PERIOD_NS - 1, b),
            None,
            "saved within the second"
        );
        assert_eq!(store.due(SAVE_PERIOD_NS, a), None, "saved again unchanged");
        assert_eq!(store.due(2 * SAVE_PERIOD_NS, b), Some(b));
    }

    #[test]
    fn the_writer_thread_saves_and_the_exit_save_has_the_last_word() {
        let d = scratch("store");
        let p = state_path(&d, "sim-autopilot");
        let key = [1u8; 32];
        let decoder = Decoder::new(Some(key));
        let mut encoder = Encoder::new(1, 1, Some(key), 1);
        let mut store = Store::new(p.clone());
        store.tick(0, &decoder, &encoder);
        let t0 = std::time::Instant::now();
        let first = loop {
            if let Ok(Some(s)) = load(&p) {
                break s;
            }
            assert!(t0.elapsed().as_secs() < 10, "the writer never saved");
            std::thread::sleep(std::time::Duration::from_millis(5));
        };
        assert_eq!(first.sent, encoder.sent());
        encoder.encode(&mavlink::dialects::common::MavMessage::HEARTBEAT(
            Default::default(),
        ));
        store.save_now(&decoder, &encoder).unwrap();
        let last = load(&p).unwrap().unwrap();
        assert_eq!(last.sent, encoder.sent());
        assert!(last.sent.unwrap().1 > first.sent.unwrap().1);
    }
}
