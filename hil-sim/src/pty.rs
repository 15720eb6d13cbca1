//! The rig's serial port: a real pseudo-terminal pair.
//!
//! The rig keeps the master; the host opens the slave by its path, like any serial
//! device. The slave handle returned by `TTYPort::pair()` is kept open for the rig's
//! lifetime: once it is closed, reads on the master fail with `BrokenPipe` whenever
//! no host has the slave open. This module owns the file descriptors; it must not
//! know frames or the controller.

use std::io;
use std::os::fd::{AsRawFd, RawFd};

use nix::errno::Errno;
use nix::fcntl::{fcntl, FcntlArg, FdFlag, OFlag};
use serialport::{SerialPort, TTYPort};

use crate::error::SimError;

/// The master side of a pty pair, non-blocking, with the slave kept alive.
#[derive(Debug)]
pub(crate) struct Pty {
    master: TTYPort,
    /// Never read or written here (that would steal the host's bytes); only kept open.
    _slave: TTYPort,
    path: String,
}

impl Pty {
    /// Creates the pair and makes the master non-blocking.
    pub(crate) fn open() -> Result<Self, SimError> {
        let (master, slave) = TTYPort::pair()?;
        let path = slave.name().ok_or(SimError::PtyNoPath)?;
        let fd = master.as_raw_fd();
        let flags = fcntl(fd, FcntlArg::F_GETFL).map_err(|e| SimError::Io {
            doing: "reading the pty master's flags",
            source: e.into(),
        })?;
        fcntl(
            fd,
            FcntlArg::F_SETFL(OFlag::from_bits_truncate(flags) | OFlag::O_NONBLOCK),
        )
        .map_err(|e| SimError::Io {
            doing: "making the pty master non-blocking",
            source: e.into(),
        })?;
        // Neither end is inherited by the processes a test or the rig's owner spawns
        // (a `zfocus` child, a `cat` on the port): a child holding the master would keep
        // the pty alive after the rig ends and would pass for the device behind it.
        for end in [master.as_raw_fd(), slave.as_raw_fd()] {
            fcntl(end, FcntlArg::F_SETFD(FdFlag::FD_CLOEXEC)).map_err(|e| SimError::Io {
                doing: "marking the pty's descriptors close-on-exec",
                source: e.into(),
            })?;
        }
        Ok(Pty {
            master,
            _slave: slave,
            path,
        })
    }

    /// Path of the slave device, e.g. `/dev/pts/3`.
    pub(crate) fn path(&self) -> &str {
        &self.path
    }

    /// The master's descriptor, for polling.
    pub(crate) fn master_fd(&self) -> RawFd {
        self.master.as_raw_fd()
    }

    /// Reads what the host has sent; `Ok(0)` when nothing is waiting.
    pub(crate) fn read_available(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match nix::unistd::read(self.master_fd(), buf) {
            Ok(n) => Ok(n),
            // EIO: no process has the slave open (cannot happen while we hold it).
            Err(Errno::EAGAIN | Errno::EINTR | Errno::EIO) => Ok(0),
            Err(e) => Err(e.into()),
        }
    }

    /// Writes as much of `bytes` as the pty takes now; returns how many it took.
    pub(crate) fn write_some(&mut self, bytes: &[u8]) -> io::Result<usize> {
        if bytes.is_empty() {
            return Ok(0);
        }
        match nix::unistd::write(self.master_fd(), bytes) {
            Ok(n) => Ok(n),
            Err(Errno::EAGAIN | Errno::EINTR) => Ok(0),
            Err(e) => Err(e.into()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};
    use std::time::Duration;

    #[test]
    fn host_opens_the_slave_by_path_and_bytes_pass_both_ways() {
        let mut pty = Pty::open().unwrap();
        assert!(pty.path().starts_with("/dev/"), "{}", pty.path());
        let mut buf = [0u8; 64];
        // Nothing sent yet: a non-blocking read finds nothing.
        assert_eq!(pty.read_available(&mut buf).unwrap(), 0);

        let mut host = serialport::new(pty.path(), 115_200)
            .timeout(Duration::from_millis(500))
            .open_native()
            .unwrap();
        host.write_all(&[1, 2, 3, 0]).unwrap();
        let mut got = Vec::new();
        for _ in 0..500 {
            let n = pty.read_available(&mut buf).unwrap();
            got.extend_from_slice(&buf[..n]);
            if got.len() >= 4 {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        assert_eq!(got, [1, 2, 3, 0]);

        assert_eq!(pty.write_some(&[9, 8, 7, 0]).unwrap(), 4);
        let mut back = [0u8; 4];
        host.read_exact(&mut back).unwrap();
        assert_eq!(back, [9, 8, 7, 0]);

        // The host closing its handle does not break the master.
        drop(host);
        assert_eq!(pty.read_available(&mut buf).unwrap(), 0);
    }
}
