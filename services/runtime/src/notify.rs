//! systemd's notify protocol (sd_notify): READY=1 once the services are open, WATCHDOG=1 from
//! the loop, STOPPING=1 on the way out. A few lines over a Unix datagram socket; without
//! NOTIFY_SOCKET (not started by systemd) every call is a no-op.

use std::os::unix::net::UnixDatagram;

/// A connection to systemd's notify socket, and the watchdog period it asked for.
#[derive(Debug)]
pub struct Notifier {
    socket: Option<(UnixDatagram, std::os::unix::net::SocketAddr)>,
    watchdog_ns: Option<u64>,
    next_ping_ns: u64,
}

impl Notifier {
    /// Reads NOTIFY_SOCKET and WATCHDOG_USEC from the environment.
    pub fn from_env() -> Notifier {
        let watchdog_ns = std::env::var("WATCHDOG_USEC")
            .ok()
            .and_then(|v| v.parse::<u64>().ok())
            .map(|us| us * 1000);
        let socket = std::env::var("NOTIFY_SOCKET").ok().and_then(|path| {
            let addr = if let Some(name) = path.strip_prefix('@') {
                use std::os::linux::net::SocketAddrExt;
                std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()).ok()?
            } else {
                std::os::unix::net::SocketAddr::from_pathname(&path).ok()?
            };
            let sock = UnixDatagram::unbound().ok()?;
            Some((sock, addr))
        });
        if std::env::var("NOTIFY_SOCKET").is_ok() && socket.is_none() {
            tracing::warn!("NOTIFY_SOCKET is set but cannot be used: no notifications to systemd");
        }
        Notifier {
            socket,
            watchdog_ns,
            next_ping_ns: 0,
        }
    }

    /// Whether systemd is listening.
    pub fn enabled(&self) -> bool {
        self.socket.is_some()
    }

    fn send(&self, msg: &str) {
        if let Some((sock, addr)) = &self.socket {
            if let Err(e) = sock.send_to_addr(msg.as_bytes(), addr) {
                tracing::warn!("sd_notify {msg:?}: {e}");
            }
        }
    }

    /// READY=1: the services are open.
    pub fn ready(&self) {
        self.send("READY=1");
    }

    /// STOPPING=1.
    pub fn stopping(&self) {
        self.send("STOPPING=1");
    }

    /// WATCHDOG=1 if half the watchdog period has passed since the last one; call every tick.
    pub fn watchdog(&mut self, now_ns: u64) {
        if let Some(period) = self.watchdog_ns {
            if now_ns >= self.next_ping_ns {
                self.next_ping_ns = now_ns + period / 2;
                self.send("WATCHDOG=1");
            }
        }
    }
}
