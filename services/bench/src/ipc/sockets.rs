//! The socket transports: `UDP loopback` and `Unix datagram` (one datagram per message), and
//! the sweep's `Unix stream` (each message an 8-byte little-endian length, then the payload).
//! Every message is the plan's size with the 16-byte header (stamp, sequence number) first;
//! the sender writes the whole payload into its buffer before it stamps, the receiver stamps
//! once the whole message has been copied into its buffer.

use std::io::{Read, Write};
use std::net::UdpSocket;
use std::os::unix::net::{UnixDatagram, UnixListener, UnixStream};
use std::time::Duration;

use gecko_runtime::now_ns;

use super::link::{
    io, is_timeout, read_header, read_u64, send_paced, write_header, Collected, Collector, Plan,
    Rx, SenderStatus, TempDir, Tx, FIRST_TIMEOUT_NS, SLICE,
};
use super::peer::{from_peer, Kind, Launcher, SenderArgs};
use super::IpcError;

/// The UDP receiver's SO_RCVBUF request \[bytes\].
const UDP_RCVBUF: usize = 4 << 20;
/// The length prefix of a Unix stream message \[bytes\].
const LEN_BYTES: usize = 8;
/// A socket sender gives up on a send blocked this long.
const WRITE_TIMEOUT: Duration = Duration::from_secs(5);

// ---------------------------------------------------------------------------------------------
// The receivers.

/// A datagram socket, as the receiver reads it.
trait Datagrams {
    fn recv(&self, buf: &mut [u8]) -> std::io::Result<usize>;
}

impl Datagrams for UdpSocket {
    fn recv(&self, buf: &mut [u8]) -> std::io::Result<usize> {
        UdpSocket::recv(self, buf)
    }
}

impl Datagrams for UnixDatagram {
    fn recv(&self, buf: &mut [u8]) -> std::io::Result<usize> {
        UnixDatagram::recv(self, buf)
    }
}

/// Blocks in `recv` (with a read timeout of one slice) for the next datagram.
struct DatagramRx<S> {
    socket: S,
    /// One byte more than expected, so that a longer datagram is seen as such.
    buf: Vec<u8>,
    size: usize,
    /// For the error: "receive UDP", ...
    what: &'static str,
}

impl<S: Datagrams> Rx for DatagramRx<S> {
    fn step(&mut self, c: &mut Collector) -> Result<(), IpcError> {
        match self.socket.recv(&mut self.buf) {
            Ok(len) => {
                let t = now_ns();
                let (stamp, seq) = read_header(self.buf.get(..len).unwrap_or_default(), self.size)?;
                c.push(seq, stamp, t);
                Ok(())
            }
            Err(e) if is_timeout(&e) => Ok(()),
            Err(e) => Err(io(self.what)(e)),
        }
    }
}

/// Accepts the sender's connection, then reads (with a read timeout of one slice) until one
/// whole message is in.
struct StreamRx {
    listener: Option<UnixListener>,
    stream: Option<UnixStream>,
    buf: Vec<u8>,
    filled: usize,
    size: usize,
}

impl Rx for StreamRx {
    fn connect(&mut self, sender: &mut dyn SenderStatus) -> Result<(), IpcError> {
        let Some(listener) = self.listener.take() else {
            return Ok(());
        };
        let end = now_ns().saturating_add(FIRST_TIMEOUT_NS);
        let stream = loop {
            match listener.accept() {
                Ok((s, _)) => break s,
                Err(e) if is_timeout(&e) => {}
                Err(e) => return Err(io("accept the peer")(e)),
            }
            if let Some(r) = sender.ended() {
                return Err(IpcError::Peer(match r {
                    Err(reason) => reason,
                    Ok(()) => "it ended without connecting".into(),
                }));
            }
            if now_ns() > end {
                return Err(IpcError::Timeout("waiting for the peer to connect".into()));
            }
            std::thread::sleep(Duration::from_micros(200));
        };
        stream
            .set_nonblocking(false)
            .and_then(|()| stream.set_read_timeout(Some(SLICE)))
            .map_err(io("set up the stream"))?;
        self.stream = Some(stream);
        Ok(())
    }

    fn step(&mut self, c: &mut Collector) -> Result<(), IpcError> {
        let Some(stream) = self.stream.as_mut() else {
            return Err(IpcError::Protocol("not connected".into()));
        };
        let frame = self.buf.len();
        loop {
            let Some(rest) = self.buf.get_mut(self.filled..) else {
                return Err(IpcError::Protocol("frame overrun".into()));
            };
            match stream.read(rest) {
                Ok(0) => {
                    c.eof = true;
                    return Ok(());
                }
                Ok(k) => {
                    self.filled += k;
                    if self.filled == frame {
                        let t = now_ns();
                        self.filled = 0;
                        let len = read_u64(&self.buf, 0).unwrap_or(0);
                        if len != self.size as u64 {
                            return Err(IpcError::Protocol(format!(
                                "length prefix {len} where {} was expected",
                                self.size
                            )));
                        }
                        let payload = self.buf.get(LEN_BYTES..).unwrap_or_default();
                        let (stamp, seq) = read_header(payload, self.size)?;
                        c.push(seq, stamp, t);
                        return Ok(());
                    }
                }
                Err(e) if is_timeout(&e) => return Ok(()),
                Err(e) => return Err(io("read the Unix stream")(e)),
            }
        }
    }
}

/// `UDP loopback` and `UDP loopback <size> B`.
pub(super) fn udp(plan: &Plan, launcher: &Launcher<'_>) -> Result<Collected, IpcError> {
    let socket = UdpSocket::bind("127.0.0.1:0").map_err(io("bind a UDP socket"))?;
    socket
        .set_read_timeout(Some(SLICE))
        .map_err(io("set the UDP read timeout"))?;
    // A deep receive queue, so that a preempted receiver queues (and shows it) rather than
    // drops; best effort: the kernel caps it at net.core.rmem_max.
    if let Err(e) =
        nix::sys::socket::setsockopt(&socket, nix::sys::socket::sockopt::RcvBuf, &UDP_RCVBUF)
    {
        tracing::debug!("ipc bench: UDP SO_RCVBUF {UDP_RCVBUF}: {e}");
    }
    let addr = socket.local_addr().map_err(io("read the UDP address"))?;
    let args = plan.sender_args(Kind::Udp, &addr.to_string());
    let rx = DatagramRx {
        socket,
        buf: vec![0u8; plan.size + 1],
        size: plan.size,
        what: "receive UDP",
    };
    from_peer(plan, launcher, &args, rx)
}

/// `Unix datagram`.
pub(super) fn unix_dgram(plan: &Plan, launcher: &Launcher<'_>) -> Result<Collected, IpcError> {
    let dir = TempDir::new()?;
    let (path, target) = dir.file("rx.sock")?;
    let socket = UnixDatagram::bind(&path).map_err(io("bind a Unix datagram socket"))?;
    socket
        .set_read_timeout(Some(SLICE))
        .map_err(io("set the Unix datagram read timeout"))?;
    let args = plan.sender_args(Kind::UnixDgram, &target);
    let rx = DatagramRx {
        socket,
        buf: vec![0u8; plan.size + 1],
        size: plan.size,
        what: "receive a Unix datagram",
    };
    // The directory outlives the socket and the peer.
    let r = from_peer(plan, launcher, &args, rx);
    drop(dir);
    r
}

/// `Unix stream <size> B`.
pub(super) fn unix_stream(plan: &Plan, launcher: &Launcher<'_>) -> Result<Collected, IpcError> {
    let dir = TempDir::new()?;
    let (path, target) = dir.file("stream.sock")?;
    let listener = UnixListener::bind(&path).map_err(io("bind a Unix stream socket"))?;
    listener
        .set_nonblocking(true)
        .map_err(io("make the listener non-blocking"))?;
    let args = plan.sender_args(Kind::UnixStream, &target);
    let rx = StreamRx {
        listener: Some(listener),
        stream: None,
        buf: vec![0u8; LEN_BYTES + plan.size],
        filled: 0,
        size: plan.size,
    };
    let r = from_peer(plan, launcher, &args, rx);
    drop(dir);
    r
}

// ---------------------------------------------------------------------------------------------
// The senders.

/// A socket, as the sender writes one whole message to it.
trait Wire {
    fn send_all(&mut self, msg: &[u8]) -> std::io::Result<()>;
}

/// A datagram goes out whole or not at all; a short send is an error.
fn whole(sent: usize, msg: &[u8]) -> std::io::Result<()> {
    if sent == msg.len() {
        Ok(())
    } else {
        Err(std::io::Error::other(format!(
            "sent {sent} of {} B",
            msg.len()
        )))
    }
}

impl Wire for UdpSocket {
    fn send_all(&mut self, msg: &[u8]) -> std::io::Result<()> {
        whole(self.send(msg)?, msg)
    }
}

impl Wire for UnixDatagram {
    fn send_all(&mut self, msg: &[u8]) -> std::io::Result<()> {
        whole(self.send(msg)?, msg)
    }
}

impl Wire for UnixStream {
    fn send_all(&mut self, msg: &[u8]) -> std::io::Result<()> {
        self.write_all(msg)
    }
}

/// Writes the whole payload (every byte the sequence number's low byte), stamps, writes the
/// header, sends the buffer. The payload starts at `header_at` (after the stream's length).
struct BytesTx<W> {
    wire: W,
    buf: Vec<u8>,
    header_at: usize,
}

impl<W: Wire> Tx for BytesTx<W> {
    #[inline]
    fn send(&mut self, seq: u64, stamp: impl FnOnce() -> u64) -> Result<u64, IpcError> {
        let payload = self.buf.get_mut(self.header_at..).unwrap_or_default();
        payload.fill(seq as u8);
        let t = stamp();
        write_header(payload, t, seq);
        self.wire.send_all(&self.buf).map_err(io("send"))?;
        Ok(t)
    }
}

/// Sends `a`'s messages over `wire`; with `length_prefix`, each after its 8-byte length.
fn send_bytes(a: &SenderArgs, wire: impl Wire, length_prefix: bool) -> Result<(), IpcError> {
    let header_at = if length_prefix { LEN_BYTES } else { 0 };
    let mut buf = vec![0u8; header_at + a.size];
    if length_prefix {
        if let Some(len) = buf.get_mut(0..LEN_BYTES) {
            len.copy_from_slice(&(a.size as u64).to_le_bytes());
        }
    }
    let mut tx = BytesTx {
        wire,
        buf,
        header_at,
    };
    send_paced(&mut tx, a.total, a.period_ns)
}

/// The sender of `UDP loopback`.
pub(super) fn send_udp(a: &SenderArgs) -> Result<(), IpcError> {
    let socket = UdpSocket::bind("127.0.0.1:0").map_err(io("bind a UDP socket"))?;
    socket
        .connect(a.target.as_str())
        .map_err(io("connect the UDP socket"))?;
    send_bytes(a, socket, false)
}

/// The sender of `Unix datagram`.
pub(super) fn send_unix_dgram(a: &SenderArgs) -> Result<(), IpcError> {
    let socket = UnixDatagram::unbound().map_err(io("open a Unix datagram socket"))?;
    socket
        .connect(&a.target)
        .map_err(io("connect the Unix datagram socket"))?;
    socket
        .set_write_timeout(Some(WRITE_TIMEOUT))
        .map_err(io("set the write timeout"))?;
    send_bytes(a, socket, false)
}

/// The sender of `Unix stream`.
pub(super) fn send_unix_stream(a: &SenderArgs) -> Result<(), IpcError> {
    let stream = UnixStream::connect(&a.target).map_err(io("connect the Unix stream"))?;
    stream
        .set_write_timeout(Some(WRITE_TIMEOUT))
        .map_err(io("set the write timeout"))?;
    send_bytes(a, stream, true)
}
