//! The serial link client: one request at a time, each answered by exactly one reply.
//!
//! Owns the port, sequence numbers, the per-try timeout, bounded retransmission of
//! the same frame, the `Hello` version check and the queue of unsolicited events.
//! It speaks only wire units ([`zfocus_protocol`]); unit conversion and the meaning
//! of answers belong to [`crate::stage`].

use std::collections::VecDeque;
use std::io::{self, Read, Write};
use std::sync::atomic::{AtomicU32, Ordering};

// The trait brings `set_timeout` and `clear` into scope for the native port type.
#[allow(unused_imports)]
use serialport::SerialPort as _;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use zfocus_protocol::{
    encode, Answer, Command, ErrorCode, Event, FirmwareVersion, FrameDecoder, Reply, Request,
    ToHost, WireFrame, MAX_FRAME_LEN, PROTOCOL_VERSION,
};

/// Baud rate the port is opened at (pseudo-terminals ignore it).
pub const BAUD_RATE: u32 = 115_200;

/// Unsolicited events kept until taken; the oldest is dropped beyond this.
pub const EVENT_QUEUE_LEN: usize = 256;

/// The port type: the native one on Unix, so the exclusive lock can be released on
/// close (`TIOCEXCL` otherwise outlives our file descriptor while another holds the
/// tty open, e.g. the simulator's pty, and a non-root reopen fails with EBUSY).
#[cfg(unix)]
type Port = serialport::TTYPort;
#[cfg(not(unix))]
type Port = Box<dyn serialport::SerialPort>;

/// How often a query that a signal may cut short looks for the signal while it waits.
const ABANDON_CHECK: Duration = Duration::from_millis(5);

/// Timeout and retry policy of a [`Link`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LinkConfig {
    /// How long one try waits for its reply.
    pub timeout: Duration,
    /// How many times a request is sent (the first send included) before giving up; at least 1.
    pub tries: u32,
    /// After `tries` went unanswered, how long a command that changes the controller's
    /// state is still retransmitted before its outcome is declared unknown. The frame is
    /// identical, so a controller that executed it answers from its reply cache and never
    /// executes it twice. Longer than the controller's watchdog (1 s), so that when it
    /// runs out the link is dead and the watchdog has stopped every axis.
    pub resolve_for: Duration,
    /// How long a wait for a reply keeps reading the port without sleeping before it
    /// sleeps in `poll` for the rest of its timeout. Zero (the default) never spins. A
    /// reply that comes within it is read without the wake-up of a sleeping thread, at
    /// the cost of a busy core while it waits: for a loop whose latency matters more
    /// than a core (`track --busy-poll-us`).
    pub busy_poll: Duration,
}

/// Default [`LinkConfig::resolve_for`].
pub const RESOLVE_FOR: Duration = Duration::from_millis(2_500);
/// Longest wait of one retransmission while resolving.
const RESOLVE_TRY_MAX: Duration = Duration::from_millis(400);

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig {
            timeout: Duration::from_millis(100),
            tries: 5,
            resolve_for: RESOLVE_FOR,
            busy_poll: Duration::ZERO,
        }
    }
}

impl LinkConfig {
    /// `timeout` and `tries` with the default [`RESOLVE_FOR`].
    pub fn with(timeout: Duration, tries: u32) -> LinkConfig {
        LinkConfig {
            timeout,
            tries,
            resolve_for: RESOLVE_FOR,
            busy_poll: Duration::ZERO,
        }
    }
}

/// Host-side counters of a [`Link`], since it was opened (reconnects included).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LinkCounters {
    /// Requests answered.
    pub replies: u32,
    /// Frames sent again after a try timed out.
    pub retransmissions: u32,
    /// Replies whose seq matched no outstanding request (late answers to an earlier try).
    pub stale_replies: u32,
    /// Received frames that were corrupt or did not decode.
    pub bad_frames: u32,
    /// Events received.
    pub events: u32,
    /// Events dropped because the queue was full.
    pub events_dropped: u32,
    /// Commands answered only while resolving, after their `tries` had gone unanswered.
    pub resolved_late: u32,
    /// Commands whose outcome stayed unknown ([`LinkError::OutcomeUnknown`]).
    pub unknown_outcomes: u32,
}

/// Where the last request's time went on the host's wall clock ([`Link::last_timings`]),
/// for the loop's latency report (`zfocus track --latency`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LinkTimings {
    /// Encoding the request into its frame (postcard, CRC, COBS).
    pub encode: Duration,
    /// Writing it to the port (every try's copies).
    pub send: Duration,
    /// From the last write until the reply's bytes were in, less their decoding: the
    /// wire (or pty), the controller's handling and its reply's way back.
    pub wait: Duration,
    /// Decoding what was read (COBS, CRC, postcard), the reply's frame included.
    pub decode: Duration,
}

/// What went wrong on the link. Every message names the port and the fix.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// No such device file.
    #[error("serial port {path} does not exist: check the cable or pass --port")]
    PortMissing {
        /// The path given.
        path: String,
    },
    /// The device exists but we may not open it.
    #[error("permission denied on {path}: add yourself to the dialout group (then log in again)")]
    PermissionDenied {
        /// The path given.
        path: String,
    },
    /// Another program holds the port exclusively.
    #[error(
        "serial port {path} is in use by another program: close it (or the other zfocus) and retry"
    )]
    PortBusy {
        /// The path given.
        path: String,
    },
    /// The path is not a terminal device.
    #[error("{path} is not a serial port: pass the controller's device, e.g. /dev/ttyACM0")]
    NotASerialPort {
        /// The path given.
        path: String,
    },
    /// Opening failed for another reason.
    // `reason` rather than `source`: the message already includes it, and a chained
    // report (anyhow's `{:#}`) would print it twice.
    #[error("cannot open serial port {path}: {reason}: check that it is the controller's port")]
    Open {
        /// The path given.
        path: String,
        /// What serialport reported.
        reason: serialport::Error,
    },
    /// Every try of a request timed out.
    #[error(
        "no answer from the controller on {path} after {after_tries} tries over {waited_ms} ms: \
         {}", others.as_deref().map_or_else(
            || format!("check that it is powered, that the cable is in and that {path} is its port"),
            |o| format!("{o} {path} open and takes the controller's replies; close it, \
                         or use one zfocus process per port"))
    )]
    NoAnswer {
        /// The port.
        path: String,
        /// Other processes that have the port open ("cat (pid 123)"), where any could
        /// be seen (Linux's /proc).
        others: Option<String>,
        /// How many times the request was sent.
        after_tries: u32,
        /// From the first send to giving up, ms.
        waited_ms: u64,
    },
    /// A command that changes the controller's state was sent, and no answer came
    /// even after retransmitting it for [`LinkConfig::resolve_for`]: the controller may
    /// or may not have executed it (once at most: retransmissions hit its reply cache).
    #[error(
        "outcome unknown: {command} was sent to the controller on {path} and no answer came \
         for {silent_ms} ms ({why}); if the controller received it, it executed it once. \
         Its watchdog stops every axis 1 s after the last frame it received; check with \
         `zfocus stage --port {path} status` before sending it again"
    )]
    OutcomeUnknown {
        /// The port.
        path: String,
        /// The command, e.g. "MoveBy".
        command: &'static str,
        /// How long the link was silent after the first send, ms.
        silent_ms: u64,
        /// What the link saw (every retransmission unanswered, the port hung up, ...).
        why: String,
    },
    /// The controller speaks another protocol version.
    #[error(
        "the controller on {path} speaks protocol version {controller}, this host speaks {host}: \
         flash matching firmware or use a matching zfocus"
    )]
    VersionMismatch {
        /// The port.
        path: String,
        /// Our [`PROTOCOL_VERSION`].
        host: u16,
        /// The controller's.
        controller: u16,
    },
    /// The controller refused the command.
    #[error("the controller refused the command: {0}")]
    Controller(ErrorCode),
    /// The reply did not fit the request (a protocol bug on one side).
    #[error("the controller on {path} answered {command} with an unexpected {answer}: host and firmware disagree on the protocol")]
    UnexpectedAnswer {
        /// The port.
        path: String,
        /// The command sent.
        command: &'static str,
        /// The kind of answer received.
        answer: &'static str,
    },
    /// The other end hung up (device unplugged, simulator gone).
    #[error(
        "serial port {path} hung up (device unplugged or the controller end closed): reconnect"
    )]
    Disconnected {
        /// The port.
        path: String,
    },
    /// Any other I/O error on an open port.
    #[error("I/O error on serial port {path}: {reason}: check the cable, then reconnect")]
    Io {
        /// The port.
        path: String,
        /// The error (in the message, not chained; see `Open`).
        reason: io::Error,
    },
}

/// A session with one controller over one serial port.
///
/// Requests are strictly one at a time: [`Link::request`] sends a frame, waits for
/// the reply with the same seq, and retransmits the *identical* frame after each
/// timeout so that the controller can recognise the retransmission and answer it
/// from its cache instead of executing the command twice.
pub struct Link {
    path: String,
    config: LinkConfig,
    /// `None` only after a failed [`Link::reconnect`].
    port: Option<Port>,
    decoder: FrameDecoder<MAX_FRAME_LEN>,
    next_seq: u16,
    events: VecDeque<Event>,
    firmware: FirmwareVersion,
    counters: LinkCounters,
    /// The last request's wall-clock split.
    timings: LinkTimings,
    /// Whether queries keep retrying after SIGINT/SIGTERM ([`Link::set_patient`]).
    patient: bool,
    /// Whether the request in flight is a query that a signal may cut short.
    abandonable: bool,
    /// Where the link learns of SIGINT/SIGTERM: [`crate::interrupt::requested`], or a
    /// test's own (the real flag is process-wide, and tests run in parallel).
    signal: fn() -> Option<i32>,
}

impl std::fmt::Debug for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Link")
            .field("path", &self.path)
            .field("config", &self.config)
            .field("open", &self.port.is_some())
            .field("next_seq", &self.next_seq)
            .field("firmware", &self.firmware)
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

impl Link {
    /// Opens `path` with the default [`LinkConfig`] and says `Hello`.
    pub fn open(path: &str) -> Result<Link, LinkError> {
        Link::open_with(path, LinkConfig::default())
    }

    /// Opens `path` at [`BAUD_RATE`], says `Hello`, and checks the protocol version.
    pub fn open_with(path: &str, config: LinkConfig) -> Result<Link, LinkError> {
        let port = open_port(path, config.timeout)?;
        let mut link = Link {
            path: path.to_owned(),
            config,
            port: Some(port),
            decoder: FrameDecoder::new(),
            next_seq: initial_seq(),
            events: VecDeque::new(),
            firmware: FirmwareVersion {
                major: 0,
                minor: 0,
                patch: 0,
            },
            counters: LinkCounters::default(),
            timings: LinkTimings::default(),
            patient: false,
            abandonable: false,
            signal: crate::interrupt::requested,
        };
        link.hello()?;
        Ok(link)
    }

    /// Closes and reopens the port, then says `Hello` again. Queued events are kept.
    pub fn reconnect(&mut self) -> Result<(), LinkError> {
        if let Some(mut old) = self.port.take() {
            release(&mut old);
        }
        self.decoder.reset();
        self.port = Some(open_port(&self.path, self.config.timeout)?);
        self.hello()
    }

    /// The port's path.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// The timeout and retry policy.
    pub fn config(&self) -> LinkConfig {
        self.config
    }

    /// The controller's firmware version, from its `Hello` answer.
    pub fn firmware(&self) -> FirmwareVersion {
        self.firmware
    }

    /// Host-side link counters.
    pub fn counters(&self) -> LinkCounters {
        self.counters
    }

    /// Where the last request's time went, on the host's wall clock.
    pub fn last_timings(&self) -> LinkTimings {
        self.timings
    }

    /// Whether queries (status, info, focus state) keep retrying after SIGINT or
    /// SIGTERM. By default they do not: a status poll that a lossy link makes wait
    /// would delay the stop the signal asks for, so after a signal a query gives up
    /// at its next retransmission ([`LinkError::NoAnswer`]). The wait for rest after
    /// a stop sets it, to read where the axis came to rest.
    pub fn set_patient(&mut self, patient: bool) {
        self.patient = patient;
    }

    /// Whether a query should be abandoned now (see [`Link::set_patient`]).
    fn abandon(&self, body: &Command) -> bool {
        !self.patient && is_query(body) && (self.signal)().is_some()
    }

    /// The seq the next request will carry.
    pub fn next_seq(&self) -> u16 {
        self.next_seq
    }

    /// Sends one command and returns its answer; a refusal is [`LinkError::Controller`].
    pub fn request(&mut self, body: Command) -> Result<Answer, LinkError> {
        self.abandonable = !self.patient && is_query(&body);
        let answer = self.request_inner(body);
        self.abandonable = false;
        answer
    }

    fn request_inner(&mut self, body: Command) -> Result<Answer, LinkError> {
        let seq = self.next_seq;
        self.next_seq = self.next_seq.wrapping_add(1);
        self.timings = LinkTimings::default();
        let encoding = Instant::now();
        // A Request is at most MAX_PAYLOAD_LEN bytes (asserted by the protocol crate's
        // tests), so this cannot fail; it is still an error rather than a panic.
        let frame = encode(&Request { seq, body }).map_err(|_| LinkError::Io {
            path: self.path.clone(),
            reason: io::Error::new(io::ErrorKind::InvalidInput, "request does not fit a frame"),
        })?;
        let tries = self.config.tries.max(1);
        let first_send = Instant::now();
        self.timings.encode = first_send - encoding;
        // A stop goes out twice back to back on each try: one corrupted copy then
        // costs no time-out (the controller's reply cache answers the second copy of
        // the same seq without executing it again).
        let copies = if matches!(body, Command::Stop { .. }) {
            2
        } else {
            1
        };
        for attempt in 0..tries {
            if attempt > 0 {
                if self.abandon(&body) {
                    return Err(self.no_answer(attempt, first_send));
                }
                self.counters.retransmissions = self.counters.retransmissions.saturating_add(1);
            }
            let answered = match self.send_copies(&frame, copies) {
                // Nothing went out yet (a partial frame fails its CRC): not executed.
                Err(e) if attempt == 0 => return Err(e),
                Err(e) => Err(e),
                Ok(()) => self.await_reply(seq),
            };
            match answered {
                Ok(Some(reply)) => {
                    self.counters.replies = self.counters.replies.saturating_add(1);
                    return reply.result.map_err(LinkError::Controller);
                }
                Ok(None) => {}
                Err(e) if changes_state(&body) => {
                    return Err(self.unknown(&body, first_send, Silence::Error(e)))
                }
                Err(e) => return Err(e),
            }
        }
        if changes_state(&body) {
            return match self.resolve(&frame, seq, copies, false) {
                Ok(answer) => answer,
                Err(why) => Err(self.unknown(&body, first_send, why)),
            };
        }
        if is_query(&body) {
            // Harmless to repeat: a lossy link gets the same window, then "no answer".
            let abandon = !self.patient;
            return match self.resolve(&frame, seq, 1, abandon) {
                Ok(answer) => answer,
                Err(Silence::Error(e)) => Err(e),
                Err(Silence::Unanswered(sent)) => Err(self.no_answer(sent, first_send)),
            };
        }
        Err(self.no_answer(tries, first_send))
    }

    fn no_answer(&self, sent: u32, first_send: Instant) -> LinkError {
        LinkError::NoAnswer {
            path: self.path.clone(),
            others: other_openers(&self.path),
            after_tries: sent,
            waited_ms: u64::try_from(first_send.elapsed().as_millis()).unwrap_or(u64::MAX),
        }
    }

    /// Keeps retransmitting the identical frame of a state-changing command whose tries
    /// went unanswered, with growing waits, for [`LinkConfig::resolve_for`]: a controller
    /// that executed it answers from its reply cache; one that never received it executes
    /// it now, once. Only when the link stays silent is the outcome unknown.
    fn resolve(
        &mut self,
        frame: &WireFrame,
        seq: u16,
        copies: u32,
        abandon_on_signal: bool,
    ) -> Result<Result<Answer, LinkError>, Silence> {
        let deadline = Instant::now() + self.config.resolve_for;
        let mut wait = self.config.timeout;
        let mut sent = self.config.tries.max(1);
        loop {
            let now = Instant::now();
            if now >= deadline || (abandon_on_signal && (self.signal)().is_some()) {
                return Err(Silence::Unanswered(sent));
            }
            wait = (wait * 2).min(RESOLVE_TRY_MAX).min(deadline - now);
            self.counters.retransmissions = self.counters.retransmissions.saturating_add(1);
            sent = sent.saturating_add(1);
            let answered = self
                .send_copies(frame, copies)
                .and_then(|()| self.read_until(Instant::now() + wait, Some(seq)));
            match answered {
                Ok(Some(reply)) => {
                    self.counters.replies = self.counters.replies.saturating_add(1);
                    self.counters.resolved_late = self.counters.resolved_late.saturating_add(1);
                    return Ok(reply.result.map_err(LinkError::Controller));
                }
                Ok(None) => {}
                Err(e) => return Err(Silence::Error(e)),
            }
        }
    }

    fn unknown(&mut self, body: &Command, first_send: Instant, why: Silence) -> LinkError {
        let why = match why {
            Silence::Unanswered(sent) => match other_openers(&self.path) {
                Some(o) => format!(
                    "sent {sent} times, never answered; {o} the port open and may have \
                     taken the replies"
                ),
                None => format!("sent {sent} times, never answered"),
            },
            Silence::Error(e) => e.to_string(),
        };
        self.counters.unknown_outcomes = self.counters.unknown_outcomes.saturating_add(1);
        LinkError::OutcomeUnknown {
            path: self.path.clone(),
            command: command_kind(body),
            silent_ms: u64::try_from(first_send.elapsed().as_millis()).unwrap_or(u64::MAX),
            why,
        }
    }

    /// Reads for up to `wait`, queueing events and discarding replies nobody waits for.
    /// Returns how many events were queued.
    pub fn pump(&mut self, wait: Duration) -> Result<usize, LinkError> {
        let before = self.counters.events;
        let deadline = Instant::now() + wait;
        // No request is outstanding, so no seq can match (None never equals Some).
        while self.read_until(deadline, None)?.is_some() {}
        Ok(self.counters.events.wrapping_sub(before) as usize)
    }

    /// The oldest queued event, if any.
    pub fn pop_event(&mut self) -> Option<Event> {
        self.events.pop_front()
    }

    /// Every queued event, oldest first.
    pub fn take_events(&mut self) -> Vec<Event> {
        self.events.drain(..).collect()
    }

    fn hello(&mut self) -> Result<(), LinkError> {
        let answer = self.request(Command::Hello {
            protocol_version: PROTOCOL_VERSION,
        });
        match answer {
            Ok(Answer::Hello {
                protocol_version,
                firmware,
            }) => {
                if protocol_version != PROTOCOL_VERSION {
                    return Err(LinkError::VersionMismatch {
                        path: self.path.clone(),
                        host: PROTOCOL_VERSION,
                        controller: protocol_version,
                    });
                }
                self.firmware = firmware;
                Ok(())
            }
            Ok(other) => Err(LinkError::UnexpectedAnswer {
                path: self.path.clone(),
                command: "Hello",
                answer: answer_kind(&other),
            }),
            Err(LinkError::Controller(ErrorCode::UnsupportedVersion { supported })) => {
                Err(LinkError::VersionMismatch {
                    path: self.path.clone(),
                    host: PROTOCOL_VERSION,
                    controller: supported,
                })
            }
            Err(e) => Err(e),
        }
    }

    fn port(&mut self) -> Result<&mut Port, LinkError> {
        match self.port.as_mut() {
            Some(p) => Ok(p),
            None => Err(LinkError::Disconnected {
                path: self.path.clone(),
            }),
        }
    }

    fn send_copies(&mut self, frame: &WireFrame, copies: u32) -> Result<(), LinkError> {
        let start = Instant::now();
        let sent = (0..copies).try_for_each(|_| self.send(frame));
        self.timings.send += start.elapsed();
        sent
    }

    fn send(&mut self, frame: &WireFrame) -> Result<(), LinkError> {
        let path = self.path.clone();
        let deadline = Instant::now() + self.config.timeout;
        let port = self.port()?;
        // A leading 0x00 ends whatever partial frame the controller may hold (from
        // line noise or a host that died mid-frame); its decoder skips empty frames.
        let mut bytes = [0u8; MAX_FRAME_LEN + 1];
        let n = frame.len() + 1;
        bytes[1..n].copy_from_slice(frame);
        // The fd is non-blocking ([`open_port`]): a full output buffer is waited out
        // (serialport polls for room before each write) until this try's timeout.
        let mut rest = &bytes[..n];
        while !rest.is_empty() {
            match port.write(rest) {
                Ok(0) => return Err(LinkError::Disconnected { path }),
                Ok(k) => rest = &rest[k..],
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted
                    ) && Instant::now() < deadline =>
                {
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(e) => return Err(io_error(&path, e)),
            }
        }
        Ok(())
    }

    /// Waits for the reply to `seq` until this try's timeout; `None` if it did not come.
    fn await_reply(&mut self, seq: u16) -> Result<Option<Reply>, LinkError> {
        let start = Instant::now();
        let decode_before = self.timings.decode;
        let reply = self.read_until(start + self.config.timeout, Some(seq));
        let decoding = self.timings.decode - decode_before;
        self.timings.wait += start.elapsed().saturating_sub(decoding);
        reply
    }

    /// Reads and decodes until a reply with seq `want` arrives or `deadline` passes.
    fn read_until(
        &mut self,
        deadline: Instant,
        want: Option<u16>,
    ) -> Result<Option<Reply>, LinkError> {
        let mut buf = [0u8; 256];
        // Only a Unix descriptor can be read without waiting ([`Link::read_now`]).
        let spin = if cfg!(unix) {
            self.config.busy_poll
        } else {
            Duration::ZERO
        };
        let spin_until = Instant::now() + spin;
        loop {
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            let n = if now < spin_until {
                match self.read_now(&mut buf)? {
                    Some(n) => n,
                    // A query a signal may cut short gives up while it spins too.
                    None if self.abandonable && (self.signal)().is_some() => return Ok(None),
                    None => {
                        std::hint::spin_loop();
                        continue;
                    }
                }
            } else {
                match self.read_sleeping(&mut buf, now, deadline)? {
                    Some(n) => n,
                    None if Instant::now() >= deadline => return Ok(None),
                    None if self.abandonable && (self.signal)().is_some() => return Ok(None),
                    None => continue,
                }
            };
            let decoding = Instant::now();
            let reply = self.absorb(&buf[..n], want);
            self.timings.decode += decoding.elapsed();
            if let Some(reply) = reply {
                return Ok(Some(reply));
            }
        }
    }

    /// Waits in the port's `poll` for bytes until `deadline` (a query a signal may cut
    /// short, until the next look for the signal) and reads them; `None` if that wait
    /// ended with none.
    fn read_sleeping(
        &mut self,
        buf: &mut [u8],
        now: Instant,
        deadline: Instant,
    ) -> Result<Option<usize>, LinkError> {
        let path = self.path.clone();
        // A query a signal may cut short looks for the signal every few ms instead
        // of waiting out its whole time-out ([`Link::set_patient`]).
        let until = if self.abandonable {
            deadline.min(now + ABANDON_CHECK)
        } else {
            deadline
        };
        let port = self.port()?;
        // A chunk may end mid-frame; the decoder keeps the partial frame for the
        // next read (or the next request).
        port.set_timeout(until - now)
            .map_err(|e| io_error(&path, e.into()))?;
        match port.read(buf) {
            Ok(0) => Err(LinkError::Disconnected { path }),
            Ok(n) => Ok(Some(n)),
            // Timed out or interrupted; or WouldBlock: the port said it had bytes, then
            // had none, because another process reading the same port took them (the fd
            // is non-blocking, so this returns instead of waiting for ever). The caller
            // waits on until its deadline.
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut
                        | io::ErrorKind::Interrupted
                        | io::ErrorKind::WouldBlock
                ) =>
            {
                Ok(None)
            }
            Err(e) => Err(io_error(&path, e)),
        }
    }

    /// Reads what the port holds without waiting: `None` if nothing is there yet.
    #[cfg(unix)]
    fn read_now(&mut self, buf: &mut [u8]) -> Result<Option<usize>, LinkError> {
        use std::os::fd::AsRawFd as _;
        let fd = self.port()?.as_raw_fd();
        // The path is cloned only for an error: this runs on every turn of the spin.
        match nix::unistd::read(fd, buf) {
            Ok(n) if n > 0 => Ok(Some(n)),
            Err(nix::errno::Errno::EAGAIN | nix::errno::Errno::EINTR) => Ok(None),
            // End of file, or a terminal whose other end closed (a pty's master, an
            // unplugged adapter), which reads EIO where serialport's poll sees the
            // hang-up: the same error.
            Ok(_) | Err(nix::errno::Errno::EIO) => Err(LinkError::Disconnected {
                path: self.path.clone(),
            }),
            Err(e) => Err(io_error(&self.path, e.into())),
        }
    }

    /// Without a non-blocking descriptor to read, there is nothing to spin on.
    #[cfg(not(unix))]
    fn read_now(&mut self, _buf: &mut [u8]) -> Result<Option<usize>, LinkError> {
        Ok(None)
    }

    /// Decodes `bytes`, queueing events; returns the reply with seq `want` if one completes.
    fn absorb(&mut self, bytes: &[u8], want: Option<u16>) -> Option<Reply> {
        let mut found = None;
        for outcome in self.decoder.feed::<ToHost>(bytes) {
            match outcome {
                Ok(ToHost::Reply(reply)) if Some(reply.seq) == want && found.is_none() => {
                    found = Some(reply);
                }
                Ok(ToHost::Reply(_)) => {
                    self.counters.stale_replies = self.counters.stale_replies.saturating_add(1);
                }
                Ok(ToHost::Event(event)) => {
                    self.counters.events = self.counters.events.saturating_add(1);
                    if self.events.len() >= EVENT_QUEUE_LEN {
                        self.events.pop_front();
                        self.counters.events_dropped =
                            self.counters.events_dropped.saturating_add(1);
                    }
                    self.events.push_back(event);
                }
                Err(_) => {
                    self.counters.bad_frames = self.counters.bad_frames.saturating_add(1);
                }
            }
        }
        found
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        if let Some(port) = self.port.as_mut() {
            release(port);
        }
    }
}

/// Whether `body` changes the controller's state (motion, tuning, faults, the lock), so
/// that an unanswered request leaves its outcome unknown. Queries, heartbeats and depth
/// measurements (a stream: the next frame supersedes a lost one) do not.
pub fn changes_state(body: &Command) -> bool {
    match body {
        Command::MoveTo { .. }
        | Command::MoveBy { .. }
        | Command::SetSpeed { .. }
        | Command::Stop { .. }
        | Command::Home { .. }
        | Command::ClearFaults
        | Command::FocusLock { .. }
        | Command::SetFilterTuning(_)
        | Command::SetLockTuning(_) => true,
        Command::Hello { .. }
        | Command::GetInfo
        | Command::GetStatus
        | Command::Heartbeat
        | Command::Measurement { .. }
        | Command::GetFocusState => false,
    }
}

/// Why [`Link::resolve`] gave up.
enum Silence {
    /// Sent this many times in all, never answered.
    Unanswered(u32),
    /// The port failed after the frame went out.
    Error(LinkError),
}

/// Whether `body` only reads the controller's state (status, info, the filter), so that
/// repeating it is harmless and a lossy link gets the resolve window for it too.
fn is_query(body: &Command) -> bool {
    matches!(
        body,
        Command::GetInfo | Command::GetStatus | Command::GetFocusState
    )
}

/// Name of a command variant, for messages.
pub fn command_kind(body: &Command) -> &'static str {
    match body {
        Command::Hello { .. } => "Hello",
        Command::GetInfo => "GetInfo",
        Command::GetStatus => "GetStatus",
        Command::MoveTo { .. } => "MoveTo",
        Command::MoveBy { .. } => "MoveBy",
        Command::SetSpeed { .. } => "SetSpeed",
        Command::Stop { .. } => "Stop",
        Command::Home { .. } => "Home",
        Command::ClearFaults => "ClearFaults",
        Command::Heartbeat => "Heartbeat",
        Command::Measurement { .. } => "Measurement",
        Command::FocusLock { .. } => "FocusLock",
        Command::SetFilterTuning(_) => "SetFilterTuning",
        Command::SetLockTuning(_) => "SetLockTuning",
        Command::GetFocusState => "GetFocusState",
    }
}

/// Name of an answer variant, for error messages.
pub fn answer_kind(answer: &Answer) -> &'static str {
    match answer {
        Answer::Hello { .. } => "Hello",
        Answer::Info(_) => "Info",
        Answer::Status(_) => "Status",
        Answer::Ack => "Ack",
        Answer::FocusState(_) => "FocusState",
    }
}

fn open_port(path: &str, timeout: Duration) -> Result<Port, LinkError> {
    let builder = serialport::new(path, BAUD_RATE).timeout(timeout);
    #[cfg(unix)]
    let opened = builder.open_native();
    #[cfg(not(unix))]
    let opened = builder.open();
    let port = opened.map_err(|e| open_error(path, e))?;
    // Non-blocking, so that a read never waits for ever: when another process reads
    // the same port (a terminal left open on it, a second zfocus), the poll that
    // serialport does before each read can report bytes that the other reader then
    // takes, and a blocking read would hang there (issue 17).
    #[cfg(unix)]
    {
        use nix::fcntl::{fcntl, FcntlArg, OFlag};
        use std::os::fd::AsRawFd as _;
        let fd = port.as_raw_fd();
        let flags = fcntl(fd, FcntlArg::F_GETFL).map_err(|e| io_error(path, io::Error::from(e)))?;
        fcntl(
            fd,
            FcntlArg::F_SETFL(OFlag::from_bits_truncate(flags) | OFlag::O_NONBLOCK),
        )
        .map_err(|e| io_error(path, io::Error::from(e)))?;
    }
    // Bytes left in the OS buffer by an earlier session are answers to nobody.
    port.clear(serialport::ClearBuffer::Input)
        .map_err(|e| open_error(path, e))?;
    Ok(port)
}

/// The other processes that have `path` open, as "cat (pid 123) also has" or
/// "cat (pid 123), minicom (pid 456) also have",
/// read from Linux's /proc (processes of other users are not visible); `None` if none
/// is seen or /proc cannot be read.
fn other_openers(path: &str) -> Option<String> {
    let target = std::fs::canonicalize(path).ok()?;
    let me = std::process::id();
    let mut found = Vec::new();
    for proc_entry in std::fs::read_dir("/proc").ok()?.flatten() {
        let Some(pid) = proc_entry
            .file_name()
            .to_str()
            .and_then(|n| n.parse::<u32>().ok())
        else {
            continue;
        };
        if pid == me {
            continue;
        }
        let Ok(fds) = std::fs::read_dir(proc_entry.path().join("fd")) else {
            continue;
        };
        let targets: Vec<std::path::PathBuf> = fds
            .flatten()
            .filter_map(|fd| std::fs::read_link(fd.path()).ok())
            .collect();
        // A process that holds a pty's master (/dev/ptmx) is the device behind the
        // port (the simulated rig holds its own slave end open too), not a reader.
        let device = targets.iter().any(|t| t.as_os_str() == "/dev/ptmx");
        if targets.contains(&target) && !device {
            let comm = std::fs::read_to_string(proc_entry.path().join("comm"))
                .map(|c| c.trim().to_owned())
                .unwrap_or_else(|_| "a process".to_owned());
            found.push(format!("{comm} (pid {pid})"));
        }
    }
    match found.len() {
        0 => None,
        1 => Some(format!("{} also has", found[0])),
        _ => Some(format!("{} also have", found.join(", "))),
    }
}

/// Releases the exclusive lock so the next open (a reconnect, the next CLI run) works.
fn release(port: &mut Port) {
    #[cfg(unix)]
    {
        // Best effort: the port is being closed either way.
        let _ = port.set_exclusive(false);
    }
    #[cfg(not(unix))]
    let _ = port;
}

/// Maps an open error to the variant whose message says what to do.
fn open_error(path: &str, e: serialport::Error) -> LinkError {
    let path_exists = std::path::Path::new(path).exists();
    match e.kind() {
        serialport::ErrorKind::Io(io::ErrorKind::NotFound) => LinkError::PortMissing {
            path: path.to_owned(),
        },
        // serialport reports a missing device and EBUSY (the port is locked) alike.
        serialport::ErrorKind::NoDevice if !path_exists => LinkError::PortMissing {
            path: path.to_owned(),
        },
        serialport::ErrorKind::NoDevice => LinkError::PortBusy {
            path: path.to_owned(),
        },
        serialport::ErrorKind::Io(io::ErrorKind::PermissionDenied) => LinkError::PermissionDenied {
            path: path.to_owned(),
        },
        _ if path_exists && !is_char_device(path) => LinkError::NotASerialPort {
            path: path.to_owned(),
        },
        _ => LinkError::Open {
            path: path.to_owned(),
            reason: e,
        },
    }
}

#[cfg(unix)]
fn is_char_device(path: &str) -> bool {
    use std::os::unix::fs::FileTypeExt;
    std::fs::metadata(path)
        .map(|m| m.file_type().is_char_device())
        .unwrap_or(false)
}

#[cfg(not(unix))]
fn is_char_device(_path: &str) -> bool {
    true
}

fn io_error(path: &str, e: io::Error) -> LinkError {
    match e.kind() {
        // serialport reports POLLHUP (the other end closed) as BrokenPipe.
        io::ErrorKind::BrokenPipe => LinkError::Disconnected {
            path: path.to_owned(),
        },
        _ => LinkError::Io {
            path: path.to_owned(),
            reason: e,
        },
    }
}

/// First seq of a link: derived from the process id, the clock and a per-process
/// counter, so that a restarted host (or a second link in one process) rarely starts
/// on the seq the controller last executed, which it would answer from its cache.
fn initial_seq() -> u16 {
    static OPENED: AtomicU32 = AtomicU32::new(0);
    let n = OPENED.fetch_add(1, Ordering::Relaxed);
    let clock = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.subsec_nanos() ^ (d.as_secs() as u32))
        .unwrap_or(0);
    seq_seed(std::process::id(), clock, n)
}

/// Mixes the seq inputs so that a change in any bit changes the result.
fn seq_seed(pid: u32, clock: u32, opened: u32) -> u16 {
    let mut x = (u64::from(pid) << 32 | u64::from(clock))
        ^ u64::from(opened).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    // splitmix64 finaliser: spreads every input bit over the 16 we keep.
    x ^= x >> 30;
    x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x ^= x >> 27;
    x = x.wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^= x >> 31;
    (x & 0xFFFF) as u16
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicBool, AtomicUsize};
    use std::sync::Arc;

    use zfocus_protocol::{Axis, Status};

    use super::*;
    use crate::fake_controller::{
        healthy_answer, reply, sample_status, FakeController, Outgoing, FAKE_FIRMWARE,
    };

    /// Tests that count retries use the default 100 ms timeout: a fake's reply takes
    /// well under 1 ms, so only a deliberate drop or delay causes a retry, even on a
    /// loaded machine.
    fn fast() -> LinkConfig {
        LinkConfig {
            timeout: Duration::from_millis(100),
            tries: 3,
            resolve_for: Duration::from_millis(600),
            busy_poll: Duration::ZERO,
        }
    }

    fn status_of(answer: Answer) -> Status {
        match answer {
            Answer::Status(s) => s,
            other => panic!("expected a status, got {other:?}"),
        }
    }

    #[test]
    fn open_says_hello_and_reads_firmware() {
        let fake = FakeController::healthy();
        let link = Link::open(fake.path()).expect("open");
        assert_eq!(link.firmware(), FAKE_FIRMWARE);
        let got = fake.received();
        assert_eq!(got.len(), 1);
        assert_eq!(
            got[0].body,
            Command::Hello {
                protocol_version: PROTOCOL_VERSION
            }
        );
        assert_eq!(link.next_seq(), got[0].seq.wrapping_add(1));
    }

    #[test]
    fn request_returns_answer_and_seq_increments() {
        let fake = FakeController::healthy();
        let mut link = Link::open(fake.path()).expect("open");
        let s = status_of(link.request(Command::GetStatus).expect("status"));
        assert_eq!(s, sample_status(false));
        link.request(Command::Heartbeat).expect("heartbeat");
        let got = fake.received();
        assert_eq!(got.len(), 3);
        assert_eq!(got[1].seq, got[0].seq.wrapping_add(1));
        assert_eq!(got[2].seq, got[0].seq.wrapping_add(2));
        assert_eq!(link.counters().replies, 3);
        assert_eq!(link.counters().retransmissions, 0);
    }

    /// A fake that swallows the first `silent` tries of every MoveBy (it never sees
    /// them, as on a link that drops them) and executes the rest, counting executions
    /// the way the firmware's reply cache does: a repeat of the last seq is not executed.
    fn swallowing_moves(silent: usize) -> (FakeController, Arc<AtomicUsize>) {
        let seen = Arc::new(AtomicUsize::new(0));
        let executed = Arc::new(AtomicUsize::new(0));
        let last_seq = Arc::new(std::sync::Mutex::new(None::<u16>));
        let fake = {
            let (seen, executed) = (Arc::clone(&seen), Arc::clone(&executed));
            FakeController::spawn(move |req| {
                if let Command::MoveBy { .. } = req.body {
                    if seen.fetch_add(1, Ordering::Relaxed) < silent {
                        return vec![];
                    }
                    let mut last = last_seq.lock().unwrap();
                    if *last != Some(req.seq) {
                        executed.fetch_add(1, Ordering::Relaxed);
                        *last = Some(req.seq);
                    }
                }
                vec![Outgoing::Msg(healthy_answer(req))]
            })
        };
        (fake, executed)
    }

    #[test]
    fn a_command_whose_tries_ran_out_is_resolved_by_the_same_frame() {
        // 3 tries lost, the 5th send (2nd while resolving) answered: applied once, Ok.
        let (fake, executed) = swallowing_moves(4);
        let mut link = Link::open_with(fake.path(), fast()).expect("open");
        let move_by = Command::MoveBy {
            axis: Axis::Piezo,
            delta_nm: 1000,
        };
        assert_eq!(link.request(move_by).expect("resolved"), Answer::Ack);
        let sent: Vec<Request> = fake
            .received()
            .into_iter()
            .filter(|r| r.body == move_by)
            .collect();
        assert_eq!(sent.len(), 5);
        assert!(sent.iter().all(|r| *r == sent[0]), "one frame, resent");
        assert_eq!(executed.load(Ordering::Relaxed), 1);
        assert_eq!(link.counters().resolved_late, 1);
        assert_eq!(link.counters().unknown_outcomes, 0);
    }

    #[test]
    fn a_command_never_answered_has_an_unknown_outcome_not_a_failure() {
        let (fake, executed) = swallowing_moves(usize::MAX);
        let mut link = Link::open_with(fake.path(), fast()).expect("open");
        let started = Instant::now();
        let err = link
            .request(Command::MoveBy {
                axis: Axis::Piezo,
                delta_nm: 1000,
            })
            .expect_err("silent");
        // The tries (3 x 100 ms) and then the resolve window (600 ms).
        let elapsed = started.elapsed();
        assert!(elapsed >= Duration::from_millis(900), "{elapsed:?}");
        assert!(elapsed < Duration::from_millis(2000), "{elapsed:?}");
        let LinkError::OutcomeUnknown {
            command, silent_ms, ..
        } = &err
        else {
            panic!("{err:?}");
        };
        assert_eq!(*command, "MoveBy");
        assert!(*silent_ms >= 900, "{silent_ms}");
        let text = err.to_string();
        assert!(
            text.starts_with("outcome unknown: MoveBy was sent"),
            "{text}"
        );
        assert!(text.contains("executed it once"), "{text}");
        assert!(!text.contains("failed"), "{text}");
        assert_eq!(executed.load(Ordering::Relaxed), 0);
        assert_eq!(link.counters().unknown_outcomes, 1);
    }

    #[test]
    fn a_query_never_answered_is_no_answer() {
        let (fake, _) = swallowing_moves(0);
        drop(fake);
        let fake = FakeController::spawn(|req| match req.body {
            Command::Hello { .. } => vec![Outgoing::Msg(healthy_answer(req))],
            _ => vec![],
        });
        let mut link = Link::open_with(fake.path(), fast()).expect("open");
        let err = link.request(Command::GetStatus).expect_err("silent");
        assert!(matches!(err, LinkError::NoAnswer { .. }), "{err:?}");
        assert_eq!(link.counters().unknown_outcomes, 0);
    }

    #[test]
    fn a_busy_polling_link_reads_the_same_answers_and_keeps_its_timeouts() {
        // The same exchange sleeping and spinning: 20 answered heartbeats, then a status
        // query the fake never answers. A spin longer than a whole try ends with the try.
        let exchange = |busy_poll: Duration| {
            let fake = FakeController::spawn(|req| match req.body {
                Command::GetStatus => vec![],
                _ => vec![Outgoing::Msg(healthy_answer(req))],
            });
            let config = LinkConfig {
                busy_poll,
                ..fast()
            };
            let mut link = Link::open_with(fake.path(), config).expect("open");
            for _ in 0..20 {
                assert!(matches!(
                    link.request(Command::Heartbeat).expect("answered"),
                    Answer::Ack
                ));
            }
            let started = Instant::now();
            let err = link.request(Command::GetStatus).expect_err("silent");
            let waited = started.elapsed();
            assert!(matches!(err, LinkError::NoAnswer { .. }), "{err:?}");
            // 3 tries of 100 ms each.
            assert!(
                waited >= Duration::from_millis(300) && waited < Duration::from_millis(1500),
                "{waited:?}"
            );
            let statuses = fake
                .received()
                .iter()
                .filter(|r| r.body == Command::GetStatus)
                .count();
            (link.counters(), statuses)
        };
        let (sleeping, sent) = exchange(Duration::ZERO);
        let (spinning, sent_spinning) = exchange(Duration::from_secs(5));
        assert_eq!(spinning, sleeping);
        assert_eq!(sent_spinning, sent);
        assert_eq!(
            (spinning.replies, spinning.bad_frames),
            (21, 0),
            "{spinning:?}"
        );
        assert!(sent >= 3, "{sent}");
    }

    #[test]
    fn lost_requests_are_retransmitted_with_the_same_seq() {
        let dropped = Arc::new(AtomicUsize::new(0));
        let fake = {
            let dropped = Arc::clone(&dropped);
            FakeController::spawn(move |req| {
                if req.body == Command::GetStatus && dropped.load(Ordering::Relaxed) < 2 {
                    dropped.fetch_add(1, Ordering::Relaxed);
                    return vec![];
                }
                vec![Outgoing::Msg(healthy_answer(req))]
            })
        };
        let mut link = Link::open_with(fake.path(), fast()).expect("open");
        let s = status_of(
            link.request(Command::GetStatus)
                .expect("status after retries"),
        );
        assert_eq!(s.axes[0].map(|a| a.position_nm), Some(50_001));
        let statuses: Vec<Request> = fake
            .received()
            .into_iter()
            .filter(|r| r.body == Command::GetStatus)
            .collect();
        assert_eq!(statuses.len(), 3, "two lost tries and one answered");
        assert!(statuses.iter().all(|r| *r == statuses[0]), "{statuses:?}");
        assert_eq!(link.counters().retransmissions, 2);
    }

    #[test]
    fn stale_replies_are_discarded() {
        // Before each status reply the fake sends a reply to an older seq.
        let fake = FakeController::spawn(|req| {
            let mut out = Vec::new();
            if req.body == Command::GetStatus {
                out.push(Outgoing::Msg(ToHost::Reply(Reply {
                    seq: req.seq.wrapping_sub(1),
                    result: Ok(Answer::Ack),
                })));
            }
            out.push(Outgoing::Msg(healthy_answer(req)));
            out
        });
        let mut link = Link::open_with(fake.path(), fast()).expect("open");
        let s = status_of(link.request(Command::GetStatus).expect("status"));
        assert_eq!(s, sample_status(false));
        assert_eq!(link.counters().stale_replies, 1);
        assert_eq!(link.counters().retransmissions, 0);
    }

    #[test]
    fn a_late_answer_to_a_retried_request_does_not_answer_the_next_one() {
        // The first try of the first GetStatus is answered late, after the host
        // has retransmitted; the retransmission is answered too. Both carry the
        // same seq, so the second copy is stale by the time the Heartbeat goes out.
        let first = Arc::new(AtomicBool::new(true));
        let fake = {
            let first = Arc::clone(&first);
            FakeController::spawn(move |req| {
                if req.body == Command::GetStatus && first.swap(false, Ordering::Relaxed) {
                    return vec![
                        // Past the first try's 100 ms, well inside the second's.
                        Outgoing::Sleep(Duration::from_millis(150)),
                        Outgoing::Msg(healthy_answer(req)),
                    ];
                }
                vec![Outgoing::Msg(healthy_answer(req))]
            })
        };
        let mut link = Link::open_with(fake.path(), fast()).expect("open");
        status_of(link.request(Command::GetStatus).expect("status"));
        let hb = link.request(Command::Heartbeat).expect("heartbeat");
        assert_eq!(hb, Answer::Ack);
        assert_eq!(link.counters().retransmissions, 1);
        assert_eq!(link.counters().stale_replies, 1);
    }

    #[test]
    fn refusal_of_hello_is_a_version_mismatch() {
        let fake = FakeController::spawn(|req| {
            vec![Outgoing::Msg(reply(
                req,
                Err(ErrorCode::UnsupportedVersion { supported: 7 }),
            ))]
        });
        let err = Link::open_with(fake.path(), fast()).expect_err("mismatch");
        match &err {
            LinkError::VersionMismatch {
                host, controller, ..
            } => {
                assert_eq!((*host, *controller), (PROTOCOL_VERSION, 7));
            }
            other => panic!("expected VersionMismatch, got {other:?}"),
        }
        assert_eq!(
            err.to_string(),
            format!(
                "the controller on {} speaks protocol version 7, this host speaks {PROTOCOL_VERSION}: \
                 flash matching firmware or use a matching zfocus",
                fake.path()
            )
        );
    }

    #[test]
    fn hello_answer_with_another_version_is_a_mismatch() {
        let fake = FakeController::spawn(|req| {
            vec![Outgoing::Msg(reply(
                req,
                Ok(Answer::Hello {
                    protocol_version: 1,
                    firmware: FAKE_FIRMWARE,
                }),
            ))]
        });
        let err = Link::open_with(fake.path(), fast()).expect_err("mismatch");
        assert!(
            matches!(
                err,
                LinkError::VersionMismatch {
                    host: PROTOCOL_VERSION,
                    controller: 1,
                    ..
                }
            ),
            "{err:?}"
        );
    }

    /// A busy-polling wait looks for the signal too: a query whose try would spin for
    /// 2 s gives up at once.
    #[test]
    fn after_a_signal_a_busy_polling_query_gives_up_at_once() {
        let fake = FakeController::spawn(|req| match req.body {
            Command::Hello { .. } => vec![Outgoing::Msg(healthy_answer(req))],
            _ => vec![],
        });
        let config = LinkConfig {
            timeout: Duration::from_secs(2),
            busy_poll: Duration::from_secs(5),
            ..fast()
        };
        let mut link = Link::open_with(fake.path(), config).expect("open");
        link.signal = || Some(2);
        let started = Instant::now();
        let err = link.request(Command::GetStatus).expect_err("silent");
        assert!(
            matches!(err, LinkError::NoAnswer { after_tries: 1, .. }),
            "{err:?}"
        );
        let waited = started.elapsed();
        assert!(waited < Duration::from_secs(1), "{waited:?}");
    }

    /// After a signal a query gives up at once (one try, not the 5-6 of
    /// `no_answer_after_bounded_tries`), so the stop the signal asks for is not held
    /// up by a status poll; with the link made patient (the wait for rest after a
    /// stop) it keeps trying as before.
    #[test]
    fn after_a_signal_a_query_gives_up_unless_the_link_is_patient() {
        let fake = FakeController::spawn(|req| match req.body {
            Command::Hello { .. } => vec![Outgoing::Msg(healthy_answer(req))],
            _ => vec![],
        });
        let mut link = Link::open_with(fake.path(), fast()).expect("open");
        link.signal = || Some(2);
        let err = link.request(Command::GetStatus).expect_err("silent");
        assert!(
            matches!(err, LinkError::NoAnswer { after_tries: 1, .. }),
            "{err:?}"
        );
        // A command that changes state is never abandoned: its outcome must be found.
        let err = link
            .request(Command::MoveBy {
                axis: Axis::Piezo,
                delta_nm: 1000,
            })
            .expect_err("silent");
        assert!(matches!(err, LinkError::OutcomeUnknown { .. }), "{err:?}");
        link.set_patient(true);
        let err = link.request(Command::GetStatus).expect_err("silent");
        let LinkError::NoAnswer { after_tries, .. } = err else {
            panic!("{err:?}");
        };
        assert!(after_tries >= 5, "{after_tries}");
        let statuses = fake
            .received()
            .into_iter()
            .filter(|r| r.body == Command::GetStatus)
            .count();
        assert_eq!(statuses as u32, 1 + after_tries);
    }

    #[test]
    fn no_answer_after_bounded_tries() {
        let fake = FakeController::spawn(|req| match req.body {
            Command::Hello { .. } => vec![Outgoing::Msg(healthy_answer(req))],
            _ => vec![],
        });
        let mut link = Link::open_with(fake.path(), fast()).expect("open");
        let started = Instant::now();
        let err = link.request(Command::GetInfo).expect_err("silent");
        let elapsed = started.elapsed();
        // 3 tries of 100 ms, then the 600 ms resolve window: waits of 200, 400, 0..
        let LinkError::NoAnswer {
            after_tries,
            waited_ms,
            ..
        } = err
        else {
            panic!("{err:?}");
        };
        assert!(elapsed >= Duration::from_millis(900), "{elapsed:?}");
        assert!((900..2000).contains(&waited_ms), "{waited_ms}");
        let infos = fake
            .received()
            .into_iter()
            .filter(|r| r.body == Command::GetInfo)
            .count();
        assert_eq!(infos as u32, after_tries);
        assert!((5..=6).contains(&after_tries), "{after_tries}");
        assert_eq!(
            err.to_string(),
            format!(
                "no answer from the controller on {p} after {after_tries} tries over {waited_ms} ms: \
                 check that it is powered, that the cable is in and that {p} is its port",
                p = fake.path()
            )
        );
    }

    #[test]
    fn zero_tries_still_sends_once() {
        let fake = FakeController::spawn(|req| match req.body {
            Command::Hello { .. } => vec![Outgoing::Msg(healthy_answer(req))],
            _ => vec![],
        });
        let config = LinkConfig::with(Duration::from_millis(20), 0);
        let mut link = Link::open_with(fake.path(), config).expect("open");
        // A heartbeat is neither a query nor a command: no resolve window.
        let err = link.request(Command::Heartbeat).expect_err("silent");
        assert!(matches!(err, LinkError::NoAnswer { after_tries: 1, .. }));
    }

    #[test]
    fn missing_port_is_named() {
        let path = "/dev/zfocus-no-such-port";
        let err = Link::open(path).expect_err("missing");
        assert!(matches!(err, LinkError::PortMissing { .. }), "{err:?}");
        assert_eq!(
            err.to_string(),
            "serial port /dev/zfocus-no-such-port does not exist: check the cable or pass --port"
        );
    }

    #[test]
    fn a_regular_file_is_not_a_serial_port() {
        let path = std::env::temp_dir().join(format!("zfocus-link-test-{}", std::process::id()));
        std::fs::write(&path, b"not a tty").expect("temp file");
        let path_str = path.to_string_lossy().into_owned();
        let err = Link::open(&path_str).expect_err("not a tty");
        let _ = std::fs::remove_file(&path);
        assert!(matches!(err, LinkError::NotASerialPort { .. }), "{err:?}");
    }

    #[test]
    fn open_errors_map_to_their_fix() {
        let denied = serialport::Error::new(
            serialport::ErrorKind::Io(io::ErrorKind::PermissionDenied),
            "Permission denied",
        );
        let err = open_error("/dev/ttyUSB0", denied);
        assert!(matches!(err, LinkError::PermissionDenied { .. }));
        assert_eq!(
            err.to_string(),
            "permission denied on /dev/ttyUSB0: add yourself to the dialout group (then log in again)"
        );
        let missing = serialport::Error::new(serialport::ErrorKind::NoDevice, "gone");
        assert!(matches!(
            open_error("/dev/zfocus-no-such-port", missing),
            LinkError::PortMissing { .. }
        ));
        // NoDevice on a path that exists is serialport's report of EBUSY.
        let busy = serialport::Error::new(serialport::ErrorKind::NoDevice, "busy");
        assert!(matches!(
            open_error("/dev/null", busy),
            LinkError::PortBusy { .. }
        ));
        let other = serialport::Error::new(serialport::ErrorKind::Unknown, "odd");
        assert!(matches!(
            open_error("/dev/null", other),
            LinkError::Open { .. }
        ));
    }

    #[test]
    fn events_are_queued_in_order() {
        let fake = FakeController::spawn(|req| {
            let mut out = Vec::new();
            if req.body == Command::GetStatus {
                out.push(Outgoing::Msg(ToHost::Event(Event::MoveDone {
                    axis: Axis::Piezo,
                    position_nm: 50_001,
                })));
            }
            out.push(Outgoing::Msg(healthy_answer(req)));
            if req.body == Command::GetStatus {
                out.push(Outgoing::Msg(ToHost::Event(Event::Homed {
                    axis: Axis::Manipulator,
                })));
            }
            out
        });
        let mut link = Link::open_with(fake.path(), fast()).expect("open");
        status_of(link.request(Command::GetStatus).expect("status"));
        // The second event follows the reply; pump picks it up.
        link.pump(Duration::from_millis(50)).expect("pump");
        assert_eq!(
            link.take_events(),
            vec![
                Event::MoveDone {
                    axis: Axis::Piezo,
                    position_nm: 50_001
                },
                Event::Homed {
                    axis: Axis::Manipulator
                }
            ]
        );
        assert_eq!(link.counters().events, 2);
        assert!(link.pop_event().is_none());
    }

    #[test]
    fn garbage_before_a_reply_is_skipped() {
        let fake = FakeController::spawn(|req| {
            vec![
                Outgoing::Raw(vec![0x13, 0x37, 0xFF, 0x00, 0x42, 0x00]),
                Outgoing::Msg(healthy_answer(req)),
            ]
        });
        let mut link = Link::open_with(fake.path(), fast()).expect("open");
        status_of(link.request(Command::GetStatus).expect("status"));
        assert_eq!(
            link.counters().bad_frames,
            4,
            "two garbage frames per request"
        );
        assert_eq!(link.counters().retransmissions, 0);
    }

    #[test]
    fn reconnect_after_a_silent_spell() {
        let silent = Arc::new(AtomicBool::new(false));
        let fake = {
            let silent = Arc::clone(&silent);
            FakeController::spawn(move |req| {
                if silent.load(Ordering::Relaxed) {
                    vec![]
                } else {
                    vec![Outgoing::Msg(healthy_answer(req))]
                }
            })
        };
        let mut link = Link::open_with(fake.path(), fast()).expect("open");
        silent.store(true, Ordering::Relaxed);
        assert!(matches!(
            link.request(Command::GetStatus),
            Err(LinkError::NoAnswer { .. })
        ));
        silent.store(false, Ordering::Relaxed);
        link.reconnect().expect("reconnect");
        status_of(
            link.request(Command::GetStatus)
                .expect("status after reconnect"),
        );
        let hellos = fake
            .received()
            .into_iter()
            .filter(|r| matches!(r.body, Command::Hello { .. }))
            .count();
        assert_eq!(hellos, 2);
    }

    #[test]
    fn hang_up_is_reported_then_reconnect_names_the_missing_port() {
        let mut fake = FakeController::healthy();
        let path = fake.path().to_owned();
        let mut link = Link::open_with(&path, fast()).expect("open");
        fake.hang_up();
        let err = link.request(Command::GetStatus).expect_err("hung up");
        assert!(matches!(err, LinkError::Disconnected { .. }), "{err:?}");
        assert_eq!(
            err.to_string(),
            format!(
                "serial port {path} hung up (device unplugged or the controller end closed): reconnect"
            )
        );
        drop(fake);
        // The pty is gone once both of its ends are closed, ours included.
        let err = link.reconnect().expect_err("gone");
        assert!(
            matches!(
                err,
                LinkError::PortMissing { .. } | LinkError::Open { .. } | LinkError::NoAnswer { .. }
            ),
            "{err:?}"
        );
    }

    /// The cable pulled while the link waits for an answer is a hang-up, sleeping or
    /// busy-polling.
    #[test]
    fn a_hang_up_during_the_wait_is_reported_sleeping_or_spinning() {
        for busy_poll in [Duration::ZERO, Duration::from_secs(5)] {
            let fake = FakeController::spawn(|req| match req.body {
                Command::Hello { .. } => vec![Outgoing::Msg(healthy_answer(req))],
                _ => vec![],
            });
            let config = LinkConfig {
                timeout: Duration::from_secs(2),
                busy_poll,
                ..fast()
            };
            let mut link = Link::open_with(fake.path(), config).expect("open");
            let pulled = std::thread::spawn(move || {
                let mut fake = fake;
                std::thread::sleep(Duration::from_millis(100));
                fake.hang_up();
            });
            let started = Instant::now();
            let err = link.request(Command::GetStatus).expect_err("hung up");
            pulled.join().unwrap();
            assert!(
                matches!(err, LinkError::Disconnected { .. }),
                "busy_poll {busy_poll:?}: {err:?}"
            );
            assert!(started.elapsed() < Duration::from_secs(2), "{busy_poll:?}");
        }
    }

    #[test]
    fn seq_seed_spreads_over_inputs() {
        let seeds: std::collections::HashSet<u16> =
            (0..64).map(|n| seq_seed(1234, 5678, n)).collect();
        assert_eq!(seeds.len(), 64);
        assert_ne!(seq_seed(1, 0, 0), seq_seed(2, 0, 0));
        assert_ne!(seq_seed(1, 0, 0), seq_seed(1, 1, 0));
    }
}
