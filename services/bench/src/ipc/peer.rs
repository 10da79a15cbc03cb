//! The sending process: its arguments ([`SenderArgs`], parsed by clap from
//! `gecko bench-peer ipc ...`), its entry point ([`peer`]), and the receiver's handle on it
//! ([`Peer`]: started by a [`Launcher`], watched while the receiver waits, ended by
//! [`from_peer`]).

use std::io::Read;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::thread::JoinHandle;
use std::time::Duration;

use clap::ValueEnum;
use gecko_runtime::now_ns;

use super::link::{collect, pin, Collected, Plan, Rx, SenderStatus};
use super::{iceoryx, sockets, IpcError, HEADER_BYTES, MAX_SIZE};

#[cfg(test)]
use super::link::io;

/// The longest wait for a peer to exit once the receiver is done.
const EXIT_TIMEOUT: Duration = Duration::from_secs(5);

/// What the peer sends over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub(super) enum Kind {
    /// iceoryx2 publish-subscribe of `CommandSample`, polled by the receiver.
    #[value(name = "iceoryx2-poll")]
    IcePoll,
    /// The same, plus an iceoryx2 event after each send, for the receiver's WaitSet.
    #[value(name = "iceoryx2-event")]
    IceEvent,
    /// iceoryx2 publish-subscribe of `[u8]` slices (the size sweep).
    #[value(name = "iceoryx2-slice")]
    IceSlice,
    /// UDP datagrams to 127.0.0.1.
    #[value(name = "udp")]
    Udp,
    /// Unix datagrams.
    #[value(name = "unix-dgram")]
    UnixDgram,
    /// A Unix stream, each message length-prefixed.
    #[value(name = "unix-stream")]
    UnixStream,
}

/// The sending process's arguments: `gecko bench-peer ipc --kind K --size B --total N
/// --period-ns T [--cpu C] --target X`, written by the receiving side of `gecko bench ipc`.
// clap shows these doc comments as help text: "[ns]" is meant literally.
#[allow(rustdoc::broken_intra_doc_links)]
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct SenderArgs {
    /// What to send over.
    #[arg(long, value_enum)]
    pub(super) kind: Kind,
    /// The payload of each message [bytes], at least the 16-byte header.
    #[arg(long, value_parser = parse_size)]
    pub(super) size: usize,
    /// Messages to send, warm-up included.
    #[arg(long)]
    pub(super) total: u64,
    /// Time between two sends [ns].
    #[arg(long)]
    pub(super) period_ns: u64,
    /// Pin the sender to this CPU (default: the scheduler's choice).
    #[arg(long)]
    pub(super) cpu: Option<usize>,
    /// The iceoryx2 service prefix, the UDP address or the socket path.
    #[arg(long)]
    pub(super) target: String,
}

fn parse_size(text: &str) -> Result<usize, String> {
    let size: usize = text.parse().map_err(|e| format!("{e}"))?;
    if (HEADER_BYTES..=MAX_SIZE + 8).contains(&size) {
        Ok(size)
    } else {
        Err(format!(
            "{size} B is outside {HEADER_BYTES} B .. {} B",
            MAX_SIZE + 8
        ))
    }
}

impl SenderArgs {
    /// The arguments after `bench-peer ipc` that parse back into `self`.
    pub(super) fn to_args(&self) -> Vec<String> {
        let kind = self
            .kind
            .to_possible_value()
            .map(|v| v.get_name().to_string())
            .unwrap_or_default();
        let mut args = vec![
            format!("--kind={kind}"),
            format!("--size={}", self.size),
            format!("--total={}", self.total),
            format!("--period-ns={}", self.period_ns),
        ];
        if let Some(cpu) = self.cpu {
            args.push(format!("--cpu={cpu}"));
        }
        args.push(format!("--target={}", self.target));
        args
    }
}

/// The sending process, called by `gecko bench-peer ipc <args>` with the arguments [`run`]
/// passed: sends the messages, then returns.
///
/// [`run`]: super::run
pub fn peer(a: &SenderArgs) -> Result<(), IpcError> {
    gecko_runtime::quiet_iceoryx2();
    if let Some(cpu) = a.cpu {
        pin(cpu)?;
    }
    match a.kind {
        Kind::IcePoll => iceoryx::send_command(a, false),
        Kind::IceEvent => iceoryx::send_command(a, true),
        Kind::IceSlice => iceoryx::send_slice(a),
        Kind::Udp => sockets::send_udp(a),
        Kind::UnixDgram => sockets::send_unix_dgram(a),
        Kind::UnixStream => sockets::send_unix_stream(a),
    }
}

/// Starts the sender for `args`, runs [`collect`] over `rx`, drops `rx` (its ports and
/// sockets: an iceoryx2 sender keeps its samples until the subscriber has left), then ends
/// the peer. The collection's error comes first (it says more than the peer's exit).
pub(super) fn from_peer(
    plan: &Plan,
    launcher: &Launcher<'_>,
    args: &SenderArgs,
    mut rx: impl Rx,
) -> Result<Collected, IpcError> {
    let mut peer = launcher.spawn(args)?;
    let result = rx
        .connect(&mut peer)
        .and_then(|()| collect(plan, &mut rx, &mut peer));
    drop(rx);
    match result {
        // The receiver ran out of time: the peer is late too, and is not waited for.
        Ok(c) if c.partial.is_some() => {
            peer.kill();
            Ok(c)
        }
        result => {
            let exit = peer.finish(EXIT_TIMEOUT);
            let c = result?;
            exit?;
            Ok(c)
        }
    }
}

/// How the peer is started.
pub(super) enum Launcher<'a> {
    /// `exe bench-peer ipc <args>`.
    Exe(&'a Path),
    /// [`peer`] on a thread of this process.
    #[cfg(test)]
    Thread,
}

impl Launcher<'_> {
    fn spawn(&self, args: &SenderArgs) -> Result<Peer, IpcError> {
        match self {
            Launcher::Exe(exe) => {
                let spawn_err = |source| IpcError::Spawn {
                    exe: exe.display().to_string(),
                    source,
                };
                let mut child = Command::new(exe)
                    .args(["bench-peer", "ipc"])
                    .args(args.to_args())
                    .stdin(Stdio::null())
                    .stdout(Stdio::null())
                    .stderr(Stdio::piped())
                    .spawn()
                    .map_err(spawn_err)?;
                // Read the peer's stderr as it comes (a full pipe would block it), for the error.
                let stderr = match child.stderr.take() {
                    Some(mut pipe) => std::thread::Builder::new()
                        .name("bench-peer-stderr".into())
                        .spawn(move || {
                            let mut text = Vec::new();
                            let _ = pipe.read_to_end(&mut text);
                            text
                        })
                        .ok(),
                    None => None,
                };
                Ok(Peer {
                    inner: PeerInner::Process { child, stderr },
                    exit: None,
                })
            }
            #[cfg(test)]
            Launcher::Thread => {
                let args = args.clone();
                let h = std::thread::Builder::new()
                    .name("bench-peer".into())
                    .spawn(move || peer(&args))
                    .map_err(io("spawn the peer thread"))?;
                Ok(Peer {
                    inner: PeerInner::Thread(Some(h)),
                    exit: None,
                })
            }
        }
    }
}

/// The running sender, as the receiver sees it; killed on drop if it has not ended.
pub(super) struct Peer {
    inner: PeerInner,
    /// How it ended, once it has.
    exit: Option<Result<(), String>>,
}

enum PeerInner {
    Process {
        child: Child,
        stderr: Option<JoinHandle<Vec<u8>>>,
    },
    #[cfg(test)]
    Thread(Option<JoinHandle<Result<(), IpcError>>>),
}

impl SenderStatus for Peer {
    fn ended(&mut self) -> Option<Result<(), String>> {
        self.poll()
    }
}

impl Peer {
    /// How the peer ended, or None while it runs.
    fn poll(&mut self) -> Option<Result<(), String>> {
        if self.exit.is_none() {
            self.exit = match &mut self.inner {
                PeerInner::Process { child, stderr } => match child.try_wait() {
                    Ok(None) => None,
                    Ok(Some(status)) if status.success() => Some(Ok(())),
                    Ok(Some(status)) => {
                        let text = stderr
                            .take()
                            .and_then(|h| h.join().ok())
                            .map(|t| String::from_utf8_lossy(&t).trim().to_string())
                            .unwrap_or_default();
                        let tail: String = {
                            let chars: Vec<char> = text.chars().collect();
                            chars[chars.len().saturating_sub(2000)..].iter().collect()
                        };
                        Some(Err(if tail.is_empty() {
                            format!("{status}")
                        } else {
                            format!("{status}: {tail}")
                        }))
                    }
                    Err(e) => Some(Err(format!("cannot wait for it: {e}"))),
                },
                #[cfg(test)]
                PeerInner::Thread(h) => {
                    if h.as_ref().is_some_and(|h| h.is_finished()) {
                        h.take().map(|h| match h.join() {
                            Ok(Ok(())) => Ok(()),
                            Ok(Err(e)) => Err(e.to_string()),
                            Err(_) => Err("the peer thread panicked".into()),
                        })
                    } else {
                        None
                    }
                }
            };
        }
        self.exit.clone()
    }

    /// Waits up to `timeout` for the peer to end (then kills it); Ok if it succeeded.
    fn finish(mut self, timeout: Duration) -> Result<(), IpcError> {
        let end = now_ns().saturating_add(timeout.as_nanos() as u64);
        loop {
            if let Some(r) = self.poll() {
                return r.map_err(IpcError::Peer);
            }
            if now_ns() > end {
                self.kill();
                return Err(IpcError::Timeout("waiting for the peer to exit".into()));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn kill(&mut self) {
        if self.exit.is_some() {
            return;
        }
        match &mut self.inner {
            PeerInner::Process { child, .. } => {
                let _ = child.kill();
                let _ = child.wait();
            }
            // A thread cannot be killed; it ends by itself (every wait of the sender is bounded).
            #[cfg(test)]
            PeerInner::Thread(_) => {}
        }
        self.exit = Some(Err("killed".into()));
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        self.kill();
    }
}
