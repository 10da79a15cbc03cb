//! The byte links under MAVLink: UDP (`udpin:`, `udpout:`), a serial port (the serialport
//! crate), and a pseudo-terminal that the sim-autopilot creates to stand in for its UART.
//!
//! Device paths are trusted only in directories nobody else can write: the pty's link is
//! made in a directory the sim-autopilot creates itself (mode 0700) or that is already its
//! own and not group/world-writable; a serial port is opened only from a directory owned by
//! root or the running user that others cannot write (so nobody can plant a symlink to a
//! fake autopilot there). See [`check_dir`].
//!
//! Every operation is non-blocking: `recv` returns `None` when nothing is there, and `send`
//! drops a whole frame (the caller counts it) rather than wait for a full buffer; a stream
//! link queues what a write did not take ([`TxQueue`]) so that frames are never cut.

use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::os::fd::OwnedFd;
use std::path::{Path, PathBuf};
use std::time::Duration;

use gecko_config::LinkAddress;

/// Why a link could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The address did not resolve or could not be bound.
    #[error("{link}: {reason}")]
    Open {
        /// The link as configured.
        link: String,
        /// What went wrong.
        reason: String,
    },
}

fn open_err(link: &LinkAddress, reason: impl std::fmt::Display) -> LinkError {
    LinkError::Open {
        link: link.to_string(),
        reason: reason.to_string(),
    }
}

/// An open link.
pub enum Link {
    /// A UDP socket; `peer` is where frames go (fixed for udpout, the last sender for udpin).
    Udp {
        /// The socket (non-blocking).
        socket: UdpSocket,
        /// Where to send.
        peer: Option<SocketAddr>,
        /// udpin: follow the sender of the newest accepted frame.
        follow_sender: bool,
        /// The sender of the newest datagram, not yet trusted.
        last_from: Option<SocketAddr>,
    },
    /// A serial port.
    Serial {
        /// The port (writes time out after 1 ms).
        port: Box<dyn serialport::SerialPort>,
        /// Bytes not yet written.
        tx: TxQueue,
    },
    /// The master side of a pseudo-terminal; its slave is linked at `path`.
    Pty {
        /// The master (non-blocking).
        master: std::fs::File,
        /// Held open so that the master never reads EIO while the bridge reconnects.
        _slave: OwnedFd,
        /// The symlink to the slave, removed on drop.
        path: PathBuf,
        /// The directory made for it, removed on drop (if it is empty then).
        made_dir: Option<PathBuf>,
        /// Bytes not yet written.
        tx: TxQueue,
    },
}

/// The bytes a stream link has not written yet. A non-blocking write can take part of a
/// frame; the rest goes out on the next poll, so frames on the wire stay whole, and a frame
/// that does not fit is dropped whole (and counted by the caller).
pub struct TxQueue {
    buf: Vec<u8>,
}

/// Room for about 50 ms of a 921600-baud link.
const TX_QUEUE_BYTES: usize = 4096;

impl TxQueue {
    fn new() -> Self {
        TxQueue {
            buf: Vec::with_capacity(TX_QUEUE_BYTES),
        }
    }

    /// Queues a whole frame, or refuses it if it does not fit.
    fn push(&mut self, frame: &[u8]) -> bool {
        if self.buf.len() + frame.len() > TX_QUEUE_BYTES {
            return false;
        }
        self.buf.extend_from_slice(frame);
        true
    }

    /// Writes as much as the device takes now.
    fn flush(&mut self, w: &mut impl Write) -> std::io::Result<()> {
        let mut done = 0;
        while done < self.buf.len() {
            match w.write(&self.buf[done..]) {
                Ok(0) => break,
                Ok(n) => done += n,
                Err(e)
                    if matches!(
                        e.kind(),
                        ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
                    ) =>
                {
                    break
                }
                Err(e) => return Err(e),
            }
        }
        self.buf.drain(..done);
        Ok(())
    }
}

/// The outcome of a send.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sent {
    /// Written whole.
    Ok,
    /// Nobody to send to yet (udpin before the first datagram) or the buffer is full.
    Dropped,
}

impl Link {
    /// Opens a link.
    pub fn open(addr: &LinkAddress) -> Result<Link, LinkError> {
        match addr {
            LinkAddress::UdpIn(a) => {
                let socket = UdpSocket::bind(a.as_str()).map_err(|e| open_err(addr, e))?;
                enlarge_buffers(&socket);
                socket
                    .set_nonblocking(true)
                    .map_err(|e| open_err(addr, e))?;
                Ok(Link::Udp {
                    socket,
                    peer: None,
                    follow_sender: true,
                    last_from: None,
                })
            }
            LinkAddress::UdpOut(a) => {
                let peer = a
                    .to_socket_addrs()
                    .map_err(|e| open_err(addr, e))?
                    .next()
                    .ok_or_else(|| open_err(addr, "resolves to no address"))?;
                // A link to this machine listens on loopback only, and every udpout socket is
                // connected to its peer: the kernel drops datagrams from any other address
                // and port, so nothing but the peer reaches the link (a spoofed source
                // address still can: the peer gate and signing are for that).
                let local = match (peer.is_ipv4(), peer.ip().is_loopback()) {
                    (true, true) => "127.0.0.1:0",
                    (true, false) => "0.0.0.0:0",
                    (false, true) => "[::1]:0",
                    (false, false) => "[::]:0",
                };
                let socket = UdpSocket::bind(local).map_err(|e| open_err(addr, e))?;
                socket.connect(peer).map_err(|e| open_err(addr, e))?;
                enlarge_buffers(&socket);
                socket
                    .set_nonblocking(true)
                    .map_err(|e| open_err(addr, e))?;
                Ok(Link::Udp {
                    socket,
                    peer: Some(peer),
                    follow_sender: false,
                    last_from: None,
                })
            }
            LinkAddress::Serial { path, baud } => {
                let dir = path.parent().filter(|d| !d.as_os_str().is_empty());
                check_dir(dir.unwrap_or(Path::new(".")), Owner::RootOrUs)
                    .map_err(|e| open_err(addr, e))?;
                let port = serialport::new(path.to_string_lossy(), *baud)
                    .data_bits(serialport::DataBits::Eight)
                    .parity(serialport::Parity::None)
                    .stop_bits(serialport::StopBits::One)
                    .flow_control(serialport::FlowControl::None)
                    .timeout(Duration::from_millis(1))
                    .open()
                    .map_err(|e| open_err(addr, e))?;
                Ok(Link::Serial {
                    port,
                    tx: TxQueue::new(),
                })
            }
            LinkAddress::Pty(path) => open_pty(path).map_err(|e| open_err(addr, e)),
        }
    }

    /// Whether frames arrive one datagram at a time (UDP) or as a byte stream.
    pub fn is_datagram(&self) -> bool {
        matches!(self, Link::Udp { .. })
    }

    /// Reads what is there, without waiting.
    pub fn recv(&mut self, buf: &mut [u8]) -> std::io::Result<Option<usize>> {
        let r = match self {
            Link::Udp {
                socket, last_from, ..
            } => match socket.recv_from(buf) {
                Ok((n, from)) => {
                    *last_from = Some(from);
                    Ok(n)
                }
                Err(e) => Err(e),
            },
            Link::Serial { port, tx } => {
                tx.flush(port)?;
                match port.bytes_to_read() {
                    Ok(0) => return Ok(None),
                    Ok(_) => port.read(buf),
                    Err(e) => Err(std::io::Error::other(e)),
                }
            }
            Link::Pty { master, tx, .. } => {
                tx.flush(master)?;
                master.read(buf)
            }
        };
        match r {
            Ok(0) if !self.is_datagram() => Ok(None),
            Ok(n) => Ok(Some(n)),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => Ok(None),
            // A UDP peer that went away shows up as a refused datagram: not our error.
            Err(e) if e.kind() == ErrorKind::ConnectionRefused => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// Blocks until something can be read or `timeout` has passed: `Some(true)` if it can
    /// (or the wait failed: the next `recv` tells), `Some(false)` on the timeout. `None`: this
    /// link has no descriptor to wait on (a serial port behind the serialport crate), so
    /// the caller sleeps instead.
    pub fn wait_readable(&self, timeout: Duration) -> Option<bool> {
        use nix::poll::{ppoll, PollFd, PollFlags};
        use std::os::fd::AsFd;
        let fd = match self {
            Link::Udp { socket, .. } => socket.as_fd(),
            Link::Pty { master, .. } => master.as_fd(),
            Link::Serial { .. } => return None,
        };
        let mut fds = [PollFd::new(fd, PollFlags::POLLIN)];
        let t = nix::sys::time::TimeSpec::from_duration(timeout);
        match ppoll(&mut fds, Some(t), None) {
            Ok(0) => Some(false),
            // Readable, an error on the descriptor, or a signal (the loop checks for it).
            Ok(_) | Err(_) => Some(true),
        }
    }

    /// The address the newest datagram came from (None on serial and pty links).
    pub fn last_sender(&self) -> Option<SocketAddr> {
        match self {
            Link::Udp { last_from, .. } => *last_from,
            Link::Serial { .. } | Link::Pty { .. } => None,
        }
    }

    /// udpin: send to `to` from now on. The caller decides who the peer is (only a frame
    /// the [`crate::peer::PeerGate`] took may move it); a udpout link keeps its address.
    pub fn follow(&mut self, to: SocketAddr) {
        if let Link::Udp {
            peer,
            follow_sender: true,
            ..
        } = self
        {
            *peer = Some(to);
        }
    }

    /// Sends one frame.
    pub fn send(&mut self, frame: &[u8]) -> std::io::Result<Sent> {
        let r = match self {
            Link::Udp { socket, peer, .. } => match peer {
                Some(p) => socket.send_to(frame, *p).map(|_| ()),
                None => return Ok(Sent::Dropped),
            },
            Link::Serial { port, tx } => {
                if !tx.push(frame) {
                    return Ok(Sent::Dropped);
                }
                tx.flush(port)
            }
            Link::Pty { master, tx, .. } => {
                if !tx.push(frame) {
                    return Ok(Sent::Dropped);
                }
                tx.flush(master)
            }
        };
        match r {
            Ok(()) => Ok(Sent::Ok),
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::ConnectionRefused
                ) =>
            {
                Ok(Sent::Dropped)
            }
            Err(e) => Err(e),
        }
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        if let Link::Pty { path, made_dir, .. } = self {
            let _ = std::fs::remove_file(path);
            if let Some(d) = made_dir {
                let _ = std::fs::remove_dir(d);
            }
        }
    }
}

/// Whose directory a device path may be in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Owner {
    /// The running user's only (where the sim-autopilot links its pty).
    Us,
    /// Root's (`/dev`) or the running user's (a pty link of the same user).
    RootOrUs,
}

/// Refuses a directory that someone else could put a device or a symlink in: a symlink
/// itself, not a directory, owned by another user (or, for [`Owner::RootOrUs`], other than
/// root or us), or writable by group or others.
pub fn check_dir(dir: &Path, owner: Owner) -> Result<(), String> {
    use std::os::unix::fs::MetadataExt;
    let m = std::fs::symlink_metadata(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let euid = nix::unistd::geteuid().as_raw();
    let why = if m.file_type().is_symlink() {
        Some("is a symlink".to_string())
    } else if !m.is_dir() {
        Some("is not a directory".to_string())
    } else if !(m.uid() == euid || (owner == Owner::RootOrUs && m.uid() == 0)) {
        Some(format!(
            "belongs to uid {}, not to this process's user (uid {euid})",
            m.uid()
        ))
    } else if m.mode() & 0o022 != 0 {
        Some(format!(
            "mode {:04o}: group or others can write it",
            m.mode() & 0o7777
        ))
    } else {
        None
    };
    match why {
        Some(why) => Err(format!(
            "directory {} {why}: another user could plant a device or a symlink to a fake \
             autopilot there; use a directory of your own (mode 0700), e.g. under \
             $XDG_RUNTIME_DIR, or a missing one the sim-autopilot creates",
            dir.display()
        )),
        None => Ok(()),
    }
}

/// The pty link's directory: created with mode 0700 if missing (`Some(dir)`: made here),
/// else checked to be ours ([`check_dir`]).
fn pty_dir(dir: &Path) -> Result<Option<PathBuf>, String> {
    use std::os::unix::fs::DirBuilderExt;
    let made = match std::fs::DirBuilder::new().mode(0o700).create(dir) {
        Ok(()) => true,
        Err(e) if e.kind() == ErrorKind::AlreadyExists => false,
        Err(e) => return Err(format!("cannot create {}: {e}", dir.display())),
    };
    // Checked also when just made: it may have been replaced in between.
    check_dir(dir, Owner::Us)?;
    Ok(made.then(|| dir.to_path_buf()))
}

/// 1 MiB socket buffers: at 2000 datagrams/s the default (about 200 KiB) overflows within
/// a few hundred ms of the reader being descheduled on a loaded machine.
fn enlarge_buffers(socket: &UdpSocket) {
    use nix::sys::socket::{setsockopt, sockopt};
    for r in [
        setsockopt(socket, sockopt::RcvBuf, &(1 << 20)),
        setsockopt(socket, sockopt::SndBuf, &(1 << 20)),
    ] {
        if let Err(e) = r {
            tracing::warn!("cannot enlarge the UDP socket buffers: {e}");
        }
    }
}

fn open_pty(path: &Path) -> Result<Link, String> {
    use nix::sys::termios;
    let pty = nix::pty::openpty(None, None).map_err(|e| format!("openpty: {e}"))?;
    // Raw mode on both ends: no echo, no line discipline, 8-bit clean.
    for fd in [&pty.master, &pty.slave] {
        let mut t = termios::tcgetattr(fd).map_err(|e| format!("tcgetattr: {e}"))?;
        termios::cfmakeraw(&mut t);
        termios::tcsetattr(fd, termios::SetArg::TCSANOW, &t)
            .map_err(|e| format!("tcsetattr: {e}"))?;
    }
    let name = nix::unistd::ttyname(&pty.slave).map_err(|e| format!("ttyname: {e}"))?;
    let flags = nix::fcntl::fcntl(&pty.master, nix::fcntl::FcntlArg::F_GETFL)
        .map_err(|e| format!("fcntl: {e}"))?;
    let flags = nix::fcntl::OFlag::from_bits_truncate(flags) | nix::fcntl::OFlag::O_NONBLOCK;
    nix::fcntl::fcntl(&pty.master, nix::fcntl::FcntlArg::F_SETFL(flags))
        .map_err(|e| format!("fcntl: {e}"))?;
    // Only this user may open the slave (openpty leaves it writable by group tty).
    nix::sys::stat::fchmod(&pty.slave, nix::sys::stat::Mode::from_bits_truncate(0o600))
        .map_err(|e| format!("fchmod {}: {e}", name.display()))?;
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let made_dir = pty_dir(dir)?;
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_symlink() => {
            std::fs::remove_file(path).map_err(|e| format!("{}: {e}", path.display()))?;
        }
        Ok(_) => return Err(format!("{} exists and is not a symlink", path.display())),
        Err(_) => {}
    }
    std::os::unix::fs::symlink(&name, path).map_err(|e| format!("{}: {e}", path.display()))?;
    tracing::info!(pty = %name.display(), link = %path.display(), "pseudo-terminal ready");
    Ok(Link::Pty {
        master: std::fs::File::from(pty.master),
        _slave: pty.slave,
        path: path.to_path_buf(),
        made_dir,
        tx: TxQueue::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gecko-transport-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o700)).unwrap();
        d
    }

    fn pty(path: &Path) -> Result<Link, LinkError> {
        Link::open(&LinkAddress::Pty(path.to_path_buf()))
    }

    fn refusal(r: Result<Link, LinkError>) -> String {
        match r {
            Ok(_) => panic!("opened"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn a_udpout_link_to_loopback_listens_on_loopback_and_hears_only_its_peer() {
        let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
        let peer_addr = peer.local_addr().unwrap();
        let mut link = Link::open(&LinkAddress::UdpOut(peer_addr.to_string())).unwrap();
        let Link::Udp { socket, .. } = &link else {
            panic!("not a UDP link")
        };
        let local = socket.local_addr().unwrap();
        assert!(local.ip().is_loopback(), "bound to {local}");
        // Another sender on this machine, to the link's port: dropped by the kernel.
        let other = UdpSocket::bind("127.0.0.1:0").unwrap();
        other.send_to(b"forged", local).unwrap();
        peer.send_to(b"peer", local).unwrap();
        let mut buf = [0u8; 64];
        let t0 = std::time::Instant::now();
        let got = loop {
            if let Some(n) = link.recv(&mut buf).unwrap() {
                break buf[..n].to_vec();
            }
            assert!(t0.elapsed().as_secs() < 10, "nothing arrived");
            std::thread::sleep(std::time::Duration::from_millis(1));
        };
        assert_eq!(got, b"peer");
        assert_eq!(link.last_sender(), Some(peer_addr));
        std::thread::sleep(std::time::Duration::from_millis(20));
        assert_eq!(
            link.recv(&mut buf).unwrap(),
            None,
            "the other sender's datagram arrived"
        );
        // And what the link sends reaches the peer.
        assert_eq!(link.send(b"to peer").unwrap(), Sent::Ok);
        peer.set_read_timeout(Some(std::time::Duration::from_secs(10)))
            .unwrap();
        let (n, from) = peer.recv_from(&mut buf).unwrap();
        assert_eq!((&buf[..n], from), (&b"to peer"[..], local));
    }

    #[test]
    fn the_pty_is_linked_in_a_directory_it_makes_mode_0700_and_removes() {
        use std::os::unix::fs::MetadataExt;
        let d = scratch("pty-made");
        let dir = d.join("run");
        let link = pty(&dir.join("ttyAP")).unwrap();
        let m = std::fs::symlink_metadata(&dir).unwrap();
        assert_eq!(m.mode() & 0o777, 0o700);
        let slave = std::fs::canonicalize(dir.join("ttyAP")).unwrap();
        assert_eq!(std::fs::metadata(&slave).unwrap().mode() & 0o777, 0o600);
        drop(link);
        assert!(!dir.exists(), "the directory it made is left behind");
    }

    #[test]
    fn a_pty_directory_that_is_not_ours_is_refused() {
        let d = scratch("pty-refused");
        // Writable by others (a shared temporary directory).
        let open = d.join("open");
        std::fs::create_dir(&open).unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
        let e = refusal(pty(&open.join("ttyAP")));
        assert!(e.contains("group or others can write"), "{e}");
        assert!(!open.join("ttyAP").exists());
        // A symlink to a directory (someone else's, or ours: either way not what was named).
        let real = d.join("real");
        std::fs::create_dir(&real).unwrap();
        let sym = d.join("sym");
        std::os::unix::fs::symlink(&real, &sym).unwrap();
        let e = refusal(pty(&sym.join("ttyAP")));
        assert!(e.contains("is a symlink"), "{e}");
        // Another user's (the test can chown only as root, as in CI).
        if nix::unistd::geteuid().is_root() {
            let theirs = d.join("theirs");
            std::fs::create_dir(&theirs).unwrap();
            std::fs::set_permissions(&theirs, std::fs::Permissions::from_mode(0o700)).unwrap();
            nix::unistd::chown(&theirs, Some(nix::unistd::Uid::from_raw(4242)), None).unwrap();
            let e = refusal(pty(&theirs.join("ttyAP")));
            assert!(e.contains("belongs to uid 4242"), "{e}");
        }
    }

    #[test]
    fn a_serial_port_in_a_directory_others_can_write_is_refused() {
        let d = scratch("serial");
        let open = d.join("open");
        std::fs::create_dir(&open).unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o1777)).unwrap();
        let e = refusal(Link::open(&LinkAddress::Serial {
            path: open.join("ttyAP"),
            baud: 921_600,
        }));
        assert!(e.contains("group or others can write"), "{e}");
        // /dev is root's and nobody else's to write: checked, then the open itself fails.
        assert!(check_dir(Path::new("/dev"), Owner::RootOrUs).is_ok());
        assert!(
            check_dir(Path::new("/dev"), Owner::Us).is_ok() == nix::unistd::geteuid().is_root()
        );
    }

    /// A device that takes `per_call` bytes, then says it is full until `open` again.
    struct Slow {
        got: Vec<u8>,
        per_call: usize,
        budget: usize,
    }

    impl Write for Slow {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            if self.budget == 0 {
                return Err(ErrorKind::WouldBlock.into());
            }
            let n = b.len().min(self.per_call).min(self.budget);
            self.budget -= n;
            self.got.extend_from_slice(&b[..n]);
            Ok(n)
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn partial_writes_never_cut_a_frame_and_full_queues_drop_whole_frames() {
        let mut q = TxQueue::new();
        let mut dev = Slow {
            got: Vec::new(),
            per_call: 7,
            budget: 30,
        };
        let frame: Vec<u8> = (0..55).collect();
        assert!(q.push(&frame));
        q.flush(&mut dev).unwrap();
        assert_eq!(dev.got.len(), 30); // part of it went out
        let mut pushed = 1;
        while q.push(&frame) {
            pushed += 1;
        }
        assert!(q.buf.len() <= TX_QUEUE_BYTES && q.buf.len() + frame.len() > TX_QUEUE_BYTES);
        dev.budget = usize::MAX;
        q.flush(&mut dev).unwrap();
        assert!(q.buf.is_empty());
        // What reached the device is whole frames, in order.
        assert_eq!(dev.got.len(), pushed * frame.len());
        for chunk in dev.got.chunks(frame.len()) {
            assert_eq!(chunk, &frame[..]);
        }
    }
}
