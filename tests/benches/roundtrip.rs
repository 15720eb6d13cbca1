//! Request/reply round trip over the pty against the simulated controller, beside its
//! peer: a bare pty ping-pong of the same sizes.
//!
//! Run: `cargo bench -p zfocus-tests --bench roundtrip`. Prints the median, p99 and max of
//! 10,000 requests of each kind, each in `ROUNDS` rounds, after the same numbers for the
//! peer: an echo thread on a pty master (`poll`, `read`, `write`, nothing else) and a
//! host on the slave that writes a request-sized message and reads a reply-sized one
//! through `serialport`, as [`zfocus::link::Link`] does. The simulated rig on its
//! stepped clock answers at once, so the difference between the two is the cost of
//! the link's framing and bookkeeping, the rig thread's loop and the controller's
//! dispatch; the peer is the floor the kernel's pty sets.
//!
//! Each is measured three ways ([`Spin`]): both ends sleeping in `poll` until the
//! bytes come (the default); the host busy-polling for its answer
//! ([`LinkConfig::busy_poll`], what `track --busy-poll-us` does); and both ends
//! busy-polling (the rig too, [`SimConfig::busy_poll`]). Each end that spins takes the
//! wake-up of a sleeping thread out of its direction; what is left is the pty's own.

use std::io::{Read, Write};
use std::os::fd::AsRawFd;
use std::time::{Duration, Instant};

use nix::poll::{poll, PollFd, PollFlags};
use serialport::{SerialPort, TTYPort};
use zfocus::link::{Link, LinkConfig};
use zfocus_hil_sim::{SimConfig, SimRig};
use zfocus_protocol::{encode, Command, Reply, Request, ToHost};

const N: usize = 10_000;
const ROUNDS: usize = 3;

/// Median, p99 and max of `us`.
fn spread(mut us: Vec<f64>) -> [f64; 3] {
    us.sort_by(f64::total_cmp);
    [us[us.len() / 2], us[us.len() * 99 / 100], us[us.len() - 1]]
}

fn print(name: &str, [median, p99, max]: [f64; 3]) {
    println!("{name:<40} median {median:6.1} us, p99 {p99:6.1} us, max {max:7.1} us (n = {N})");
}

/// Which ends read without sleeping.
#[derive(Clone, Copy, PartialEq)]
enum Spin {
    Neither,
    Host,
    Both,
}

impl Spin {
    fn name(self) -> &'static str {
        match self {
            Spin::Neither => "poll",
            Spin::Host => "host busy-polls",
            Spin::Both => "both busy-poll",
        }
    }
}

/// The peer: `request` bytes out, `reply` bytes back, over a bare pty. An end that
/// spins reads without sleeping (the echo with non-blocking reads, the host with a zero
/// timeout), as the rig and the link do with `busy_poll`.
fn bare_pty(request: usize, reply: usize, spin: Spin) -> Vec<[f64; 3]> {
    let echo_spins = spin == Spin::Both;
    let host_spins = spin != Spin::Neither;
    let (master, slave) = TTYPort::pair().expect("pty pair");
    let path = slave.name().expect("slave path");
    let echo = std::thread::spawn(move || {
        let mut master = master;
        let mut buf = [0u8; 256];
        let answer = vec![0x55u8; reply];
        let mut got = 0;
        let mut idle = Instant::now();
        loop {
            let mut fds = [PollFd::new(master.as_raw_fd(), PollFlags::POLLIN)];
            let wait = if echo_spins { 0 } else { 1000 };
            if poll(&mut fds, wait).unwrap_or(0) == 0 {
                if echo_spins && idle.elapsed() < Duration::from_secs(1) {
                    std::hint::spin_loop();
                    continue;
                }
                return;
            }
            idle = Instant::now();
            match master.read(&mut buf) {
                Ok(0) | Err(_) => return,
                Ok(n) => got += n,
            }
            while got >= request {
                got -= request;
                if master.write_all(&answer).is_err() {
                    return;
                }
            }
        }
    });
    let mut host = serialport::new(&path, 115_200)
        .timeout(Duration::from_millis(500))
        .open_native()
        .expect("slave opens");
    let message = vec![0xAAu8; request];
    let mut buf = [0u8; 256];
    if host_spins {
        host.set_timeout(Duration::ZERO).expect("zero timeout");
    }
    let mut once = |host: &mut TTYPort| {
        host.write_all(&message).expect("write");
        let mut got = 0;
        while got < reply {
            match host.read(&mut buf) {
                Ok(n) => got += n,
                Err(e) if host_spins && e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => panic!("read: {e}"),
            }
        }
    };
    for _ in 0..200 {
        once(&mut host);
    }
    let rounds = (0..ROUNDS)
        .map(|_| {
            spread(
                (0..N)
                    .map(|_| {
                        let t = Instant::now();
                        once(&mut host);
                        t.elapsed().as_secs_f64() * 1e6
                    })
                    .collect(),
            )
        })
        .collect();
    drop(host);
    drop(slave);
    let _ = echo.join();
    rounds
}

/// How long an end that spins does so before it sleeps.
const BUSY_POLL: Duration = Duration::from_millis(2);

fn main() {
    for spin in [Spin::Neither, Spin::Host, Spin::Both] {
        rounds(spin);
    }
}

/// The peer's and zfocus's rounds with `spin`.
fn rounds(spin: Spin) {
    let how = spin.name();
    let rig = SimRig::spawn(SimConfig {
        busy_poll: if spin == Spin::Both {
            BUSY_POLL
        } else {
            Duration::ZERO
        },
        ..SimConfig::stepped()
    })
    .expect("rig starts");
    let config = LinkConfig {
        busy_poll: if spin == Spin::Neither {
            Duration::ZERO
        } else {
            BUSY_POLL
        },
        ..LinkConfig::default()
    };
    let mut link = Link::open_with(rig.port_path(), config).expect("link opens");
    for (name, cmd) in [
        ("Heartbeat", Command::Heartbeat),
        ("GetStatus", Command::GetStatus),
    ] {
        // The peer moves as many bytes as the link does: the request's frame plus the
        // link's leading 0x00, and the reply's frame.
        let seq = link.next_seq();
        let request = encode(&Request { seq, body: cmd }).expect("encodes").len() + 1;
        let answer = link.request(cmd).expect("answered");
        let reply = encode(&ToHost::Reply(Reply {
            seq,
            result: Ok(answer),
        }))
        .expect("encodes")
        .len();
        for (round, s) in bare_pty(request, reply, spin).into_iter().enumerate() {
            print(
                &format!(
                    "peer: bare pty {request} B / {reply} B, {how}, round {}",
                    round + 1
                ),
                s,
            );
        }
        for _ in 0..200 {
            link.request(cmd).expect("warm-up");
        }
        for round in 0..ROUNDS {
            let us = (0..N)
                .map(|_| {
                    let t = Instant::now();
                    link.request(cmd).expect("request answered");
                    t.elapsed().as_secs_f64() * 1e6
                })
                .collect();
            print(
                &format!("zfocus {name}, {how}, round {}", round + 1),
                spread(us),
            );
        }
    }
    let c = link.counters();
    println!("host counters ({how}): {c:?}");
}
